"""A client of the approximator service over a given Zenoh session: fit, act, and the
fallback an agent uses for states its Q-table does not know (with a timeout, counting what
fails)."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence

import zenoh

from bus.approximation import ActRequest, ActResult, ErrorReply, FitRequest, FitResult
from bus.codec import MessageError
from bus.errors import AskFailed, ReasonError
from bus.keys import Keys
from bus.session import payload_bytes

log = logging.getLogger("wolfpack.approximator")
_NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE


class ServiceError(ReasonError, RuntimeError):
    """The service refused a request (``reason`` as in its error reply) or did not answer."""


class ApproximatorClient:
    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session = session
        self.keys = keys

    def _get(self, key: str, payload: bytes, decode, timeout: float):
        """The first reply that decodes: consolidation off, so it is handed over as soon
        as it arrives (not held until the query's final message)."""
        last = ServiceError("timeout", f"no reply on {key} within {timeout:g}s")
        for reply in self.session.get(
            key, payload=payload, consolidation=_NO_CONSOLIDATION, timeout=timeout
        ):
            if reply.ok is not None:
                try:
                    return decode(payload_bytes(reply.ok))
                except MessageError as exc:
                    last = ServiceError("malformed", f"bad reply on {key}: {exc}")
                    continue
            try:
                err = ErrorReply.decode(payload_bytes(reply.err))
                last = ServiceError(err.reason, err.message)
            except MessageError:
                last = ServiceError("error", payload_bytes(reply.err).decode(errors="replace"))
        raise last

    def fit(
        self, methods: Sequence[str], options: dict | None = None, *, timeout: float = 300.0
    ) -> FitResult:
        req = FitRequest(tuple(methods), dict(options or {})).encode()
        return self._get(self.keys.approximator_fit, req, FitResult.decode, timeout)

    def act(
        self, states, method: str, *, timeout: float = 1.0, agent: int | None = None
    ) -> ActResult:
        """Actions for ``states``: every agent's, or with ``agent`` that agent's alone (a
        service that predates the field answers every agent's: look the column up in
        ``agents`` either way)."""
        req = ActRequest(tuple(tuple(int(x) for x in s) for s in states), method, agent).encode()
        return self._get(self.keys.approximator_act, req, ActResult.decode, timeout)


class BusFallback:
    """``Robot.fallback`` over the bus: asks ``approximator/act`` for one state and returns
    this agent's action, or None (the robot then uses its own greedy action) on a timeout or
    an error, counting each by reason.  ``answered`` counts states the service answered."""

    def __init__(
        self, client: ApproximatorClient, agent_id: int, method: str, *, timeout: float = 0.1
    ) -> None:
        self.client = client
        self.agent_id = agent_id
        self.method = method
        self.timeout = timeout
        self.answered = 0
        self.failures: Counter[str] = Counter()

    def __call__(self, observation: Sequence[int]) -> int | None:
        try:
            res = self.client.act(
                [observation], self.method, timeout=self.timeout, agent=self.agent_id
            )
            action = res.actions[0][res.agents.index(self.agent_id)]
        except ServiceError as exc:
            self.failures[exc.reason] += 1
            n = sum(self.failures.values())
            if n <= 3 or n % 1000 == 0:
                log.warning("agent %d: approximator did not answer (%s #%d)", self.agent_id, exc, n)
            return None
        except ValueError:
            self.failures["unknown-agent"] += 1
            return None
        self.answered += 1
        return int(action)


def bus_ask(client: ApproximatorClient, agent_id: int, method: str, *, timeout: float = 0.1):
    """``agents.policy.Greedy``'s ask over the bus: one ``approximator/act`` query for
    a batch of states, waiting at most ``timeout``; this agent's column of the answer, or
    ``AskFailed`` with the reason (``timeout``, or the service's error reply's)."""

    def ask(observations: Sequence[Sequence[int]]) -> list[int]:
        try:
            res = client.act(observations, method, timeout=timeout, agent=agent_id)
        except ServiceError as exc:
            raise AskFailed(exc.reason, str(exc)) from None
        try:
            col = res.agents.index(agent_id)
        except ValueError:
            raise AskFailed("unknown-agent", f"the service answers for {res.agents}") from None
        return [row[col] for row in res.actions]

    return ask
