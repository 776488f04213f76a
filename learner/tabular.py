"""What PHC, Q-learning and hysteretic Q-learning share and no paper describes: sparse rows,
the epsilon schedule, eligibility traces, inspection and snapshots (:class:`TabularLearner`).

Each learner's own module says how it acts, how it learns and what its policy is; this one
stores, in first-visit order, a row per updated state of every table the learner's snapshot
format names (``learner.snapshot.TABLES``: "q" starts at the ``prior`` or 0, a policy
table such as "pi" starts uniform) and a visit count, as ``learner.wolf_phc`` does for
WoLF-PHC (which keeps its own, tuned, copy of this: its snapshots' bytes predate the others).

The TD step (:meth:`TabularLearner._td`) is the one of eq. 11 with two step sizes, one for
non-negative and one for negative TD errors (equal for all but the hysteretic learner), and
the optional eligibility trace of ``learner.wolf_phc``: naive Q(lambda) with replacing traces
(not cut after exploratory actions; a state's other actions are reset when it is visited).
"""

from __future__ import annotations

import random
from collections.abc import Iterator
from dataclasses import asdict
from typing import Any, ClassVar

import numpy as np

from learner.base import Prior, State
from learner.snapshot import TABLES, SnapshotError, pack_snapshot, unpack_snapshot

_TRACE_FLOOR = 1e-4  # traces below this are dropped (their Q change is negligible)


def check_common(config: Any) -> None:
    """The ranges every learner's config shares (alpha, gamma, epsilon and its schedule,
    trace_lambda), with WoLF-PHC's messages; ValueError naming the first key out of range."""
    c = config
    checks = [
        (0.0 < c.alpha <= 1.0, f"alpha must be in (0, 1], got {c.alpha}"),
        (0.0 <= c.gamma < 1.0, f"gamma must be in [0, 1), got {c.gamma}"),
        (0.0 <= c.epsilon <= 1.0, f"epsilon must be in [0, 1], got {c.epsilon}"),
        (
            0.0 <= c.epsilon_decay <= 1.0,
            f"epsilon_decay must be in [0, 1], got {c.epsilon_decay}",
        ),
        (
            0.0 <= c.epsilon_min <= c.epsilon,
            f"epsilon_min must be in [0, epsilon], got {c.epsilon_min}",
        ),
        (
            0.0 <= c.trace_lambda <= 1.0,
            f"trace_lambda must be in [0, 1], got {c.trace_lambda}",
        ),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(msg)


class TabularLearner:
    """Storage and bookkeeping of a tabular learner; a subclass names its ``Config``
    dataclass and snapshot ``FORMAT`` and writes ``act``, ``greedy_action``, ``policy`` and
    ``update``.  ``seed`` seeds the learner's own generator; no global random state is used.
    """

    Config: ClassVar[type]
    FORMAT: ClassVar[str]

    def __init__(self, n_actions: int, *, seed: int | None = None, **hyper: float) -> None:
        if not isinstance(n_actions, int) or n_actions < 2:
            raise ValueError(f"n_actions must be an int >= 2, got {n_actions!r}")
        self.config = self.Config(**hyper)
        self.n_actions = n_actions
        self.epsilon = self.config.epsilon
        self.episodes = 0
        self.prior: Prior | None = None
        self._rng = random.Random(seed)
        self._row: dict[State, int] = {}
        self._states: list[State] = []
        self._tables: dict[str, list[list[float]]] = {name: [] for name in TABLES[self.FORMAT]}
        self._q = self._tables["q"]
        self._count: list[int] = []
        self._trace: dict[tuple[int, int], float] = {}
        # replicated runs: the traces of replicas 1, 2, ... (replica 0's is _trace)
        self._slot_traces: dict[int, dict[tuple[int, int], float]] = {}
        self._actions = range(n_actions)
        self._uniform = 1.0 / n_actions
        self._gamma = self.config.gamma
        self._lambda = self.config.trace_lambda
        self._decay = self.config.gamma * self.config.trace_lambda  # a trace's factor per step

    @classmethod
    def from_config(cls, n_actions: int, config: Any, seed: int | None = None) -> TabularLearner:
        if not isinstance(config, cls.Config):
            raise TypeError(f"{cls.__name__} takes a {cls.Config.__name__}, got {config!r}")
        return cls(n_actions, seed=seed, **asdict(config))

    # -- rows -------------------------------------------------------------------------------
    def _row_of(self, state: State) -> int:
        """The row of ``state``, added if it has none (Q from the prior or 0, policies
        uniform, no visits)."""
        r = self._row.get(state)
        if r is not None:
            return r
        r = len(self._states)
        self._row[state] = r
        self._states.append(state)
        prior = self.prior
        n = self.n_actions
        for name, rows in self._tables.items():
            if name == "q":
                rows.append([float(v) for v in prior(state)] if prior else [0.0] * n)
            else:
                rows.append([self._uniform] * n)
        self._count.append(0)
        return r

    def _check_action(self, action: int) -> None:
        if not 0 <= action < self.n_actions:
            raise ValueError(f"action {action!r} outside 0..{self.n_actions - 1}")

    def _max_q(self, state: State) -> float:
        """max_a Q(state, a), 0 where unvisited."""
        r = self._row.get(state)
        return max(self._q[r]) if r is not None else 0.0

    def _argmax_at_random(self, q: list[float]) -> int:
        """argmax_a q[a], ties broken uniformly at random with the learner's generator."""
        qmax = max(q)
        if q.count(qmax) == 1:
            return q.index(qmax)
        best = [a for a in self._actions if q[a] == qmax]
        return best[self._rng.randrange(len(best))]

    # -- the TD step and its trace ----------------------------------------------------------
    def _td(self, r: int, action: int, target: float, up: float, down: float, slot: int) -> None:
        """Q(s, a) <- (1 - rate) Q(s, a) + rate * target, i.e. Q(s, a) + rate * (the TD
        error target - Q(s, a)), rate ``up`` for a non-negative TD error and ``down`` for a
        negative one; with a trace every recently visited pair of the slot's episode moves
        by rate * e * (the same TD error) too."""
        q = self._q[r]
        td = target - q[action]
        rate = up if td >= 0.0 else down
        if self._lambda > 0.0:
            trace = self._trace if slot == 0 else self._slot_traces.setdefault(slot, {})
            for a in self._actions:  # replacing traces: the state's other actions are reset
                trace.pop((r, a), None)
            decay, qs, dead = self._decay, self._q, []
            for key, e in trace.items():
                row, b = key
                qs[row][b] += rate * e * td
                e *= decay
                if e < _TRACE_FLOOR:
                    dead.append(key)
                else:
                    trace[key] = e
            for key in dead:
                del trace[key]
            if decay >= _TRACE_FLOOR:
                trace[(r, action)] = decay
        q[action] = (1.0 - rate) * q[action] + rate * target

    def _end_trace(self, slot: int) -> None:
        if slot == 0:
            self._trace.clear()
        else:
            self._slot_traces.pop(slot, None)

    def end_episode(self, slot: int = 0) -> None:
        """Close an episode (of replica ``slot``): clear its trace, count it and decay
        epsilon (every finished episode decays it, whichever replica played it)."""
        self._end_trace(slot)
        self.episodes += 1
        c = self.config
        self.epsilon = max(c.epsilon_min, self.epsilon * c.epsilon_decay)

    # -- inspection -------------------------------------------------------------------------
    def has_state(self, state: State) -> bool:
        return state in self._row

    def q_values(self, state: State) -> np.ndarray:
        r = self._row.get(state)
        return np.array(self._q[r] if r is not None else [0.0] * self.n_actions)

    def visits(self, state: State) -> int:
        """How many updates were made at ``state``."""
        r = self._row.get(state)
        return self._count[r] if r is not None else 0

    @property
    def n_states(self) -> int:
        return len(self._states)

    def states(self) -> Iterator[State]:
        """Visited states in first-visit order."""
        return iter(self._states)

    def tables(self) -> dict[str, np.ndarray]:
        """Copies of the tables as arrays, rows in :meth:`states` order."""
        shape = (len(self._states), self.n_actions)
        out = {
            name: np.array(rows, dtype=np.float64).reshape(shape)
            for name, rows in self._tables.items()
        }
        out["visits"] = np.array(self._count, dtype=np.int64)
        return out

    # -- snapshots --------------------------------------------------------------------------
    def to_snapshot(self) -> bytes:
        """Everything needed to resume this learner exactly, as versioned msgpack bytes
        (``learner.snapshot``, format :attr:`FORMAT`).  Taken between episodes, where every
        replica's trace is empty (ValueError otherwise)."""
        if any(self._slot_traces.values()):
            raise ValueError("a replica's episode is in progress: snapshots are taken between")
        return pack_snapshot(
            format_name=self.FORMAT,
            n_actions=self.n_actions,
            config=asdict(self.config),
            epsilon=self.epsilon,
            episodes=self.episodes,
            states=self._states,
            tables=self.tables(),
            trace=sorted(self._trace.items()),
            rng_state=self._rng.getstate(),
        )

    @classmethod
    def from_snapshot(cls, data: bytes) -> TabularLearner:
        """Rebuild a learner from :meth:`to_snapshot` bytes; SnapshotError if they are not a
        valid snapshot of this format (``learner.load_learner`` reads any learner's)."""
        snap = unpack_snapshot(data, cls.FORMAT)
        try:
            learner = cls(snap.n_actions, seed=0, **snap.config)
        except (TypeError, ValueError) as exc:
            raise SnapshotError(f"snapshot carries invalid hyper-parameters: {exc}") from exc
        learner.epsilon = snap.epsilon
        learner.episodes = snap.episodes
        learner._states = list(snap.states)
        learner._row = {s: i for i, s in enumerate(learner._states)}
        if len(learner._row) != len(learner._states):
            raise SnapshotError("snapshot lists a state twice")
        for name, rows in learner._tables.items():  # in place: subclasses hold these lists
            rows.extend(snap.tables[name].tolist())
        learner._count = snap.tables["visits"].tolist()
        n = len(learner._states)
        for row, a, e in snap.trace:
            if not (0 <= row < n and 0 <= a < snap.n_actions):
                raise SnapshotError("snapshot trace refers to a missing state or action")
            learner._trace[(row, a)] = e
        try:
            learner._rng.setstate(snap.rng_state)
        except (TypeError, ValueError) as exc:
            raise SnapshotError(f"snapshot generator state is invalid: {exc}") from exc
        return learner
