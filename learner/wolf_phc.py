"""The modified WoLF-PHC learner of one agent (paper section 3.1, eqs. 10-15).

Read top to bottom, one update at state s after action a, reward r and next state s':

* eq. 11   Q(s,a) <- (1 - alpha) Q(s,a) + alpha (r + gamma max_a' Q(s',a'))   (no bootstrap
           when the episode terminated at s');
* eq. 12   C(s) <- C(s) + 1;  pi_bar(s,.) <- pi_bar(s,.) + (pi(s,.) - pi_bar(s,.)) / C(s);
* eq. 15   delta = delta_win if sum_a pi(s,a) Q(s,a) > sum_a pi_bar(s,a) Q(s,a) else delta_lose;
* eqs. 13-14  every non-greedy action loses delta_sa = min(pi(s,a), delta / (|A| - 1)) and the
           greedy action gains what they lost, so pi(s,.) stays a distribution.

Acting (eq. 10 and the text below it): with probability epsilon a uniformly random action,
otherwise a sample of pi(s,.).  The paper's "exponential decay factor" lambda is read two
ways, both available: ``epsilon_decay`` multiplies epsilon after every episode, and
``trace_lambda`` > 0 adds an eligibility trace (naive Q(lambda), replacing traces) to eq. 11.

Ties in argmax_a Q(s,a) during the policy move are broken uniformly at random with the
learner's own generator; :meth:`greedy_action` (eq. 26) breaks them by pi, then by index.

Storage is sparse: only states that have been updated get a row, so arena-sized state spaces
fit.  States are ints or tuples of ints.  Unvisited states read as Q = 0, pi = uniform; a
``prior`` (a function of the state, e.g. an approximator's Q-vector) gives a new row its
first Q values instead of 0 (None by default; it is not part of snapshots).
"""

from __future__ import annotations

import random
from collections.abc import Callable, Hashable, Iterator, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from learner.snapshot import FORMAT, SnapshotError, pack_snapshot, unpack_snapshot

State = Hashable

_TRACE_FLOOR = 1e-4  # traces below this are dropped (their Q change is negligible)


@dataclass(frozen=True)
class WoLFPHCConfig:
    """Hyper-parameters of eqs. 10-15; the defaults are the grid task's Table 1."""

    alpha: float = 0.1
    gamma: float = 0.98
    delta_win: float = 0.1
    delta_lose: float = 0.35
    epsilon: float = 0.7
    epsilon_decay: float = 0.5
    epsilon_min: float = 0.0
    trace_lambda: float = 0.0

    def __post_init__(self) -> None:
        checks = [
            (0.0 < self.alpha <= 1.0, f"alpha must be in (0, 1], got {self.alpha}"),
            (0.0 <= self.gamma < 1.0, f"gamma must be in [0, 1), got {self.gamma}"),
            (0.0 < self.delta_win <= 1.0, f"delta_win must be in (0, 1], got {self.delta_win}"),
            (0.0 < self.delta_lose <= 1.0, f"delta_lose must be in (0, 1], got {self.delta_lose}"),
            (0.0 <= self.epsilon <= 1.0, f"epsilon must be in [0, 1], got {self.epsilon}"),
            (
                0.0 <= self.epsilon_decay <= 1.0,
                f"epsilon_decay must be in [0, 1], got {self.epsilon_decay}",
            ),
            (
                0.0 <= self.epsilon_min <= self.epsilon,
                f"epsilon_min must be in [0, epsilon], got {self.epsilon_min}",
            ),
            (
                0.0 <= self.trace_lambda <= 1.0,
                f"trace_lambda must be in [0, 1], got {self.trace_lambda}",
            ),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        if self.delta_lose < self.delta_win:
            raise ValueError(
                f"delta_lose ({self.delta_lose}) < delta_win ({self.delta_win}): WoLF learns fast "
                "when losing, so delta_lose must be >= delta_win (equal values give plain PHC)"
            )


class WoLFPHC:
    """A tabular WoLF-PHC learner over ``n_actions`` discrete actions.

    ``seed`` seeds the learner's own random generator (exploration, sampling pi, tie-breaks);
    no global random state is used.
    """

    def __init__(
        self,
        n_actions: int,
        *,
        alpha: float,
        gamma: float,
        delta_win: float,
        delta_lose: float,
        epsilon: float,
        seed: int | None = None,
        epsilon_decay: float = 1.0,
        epsilon_min: float = 0.0,
        trace_lambda: float = 0.0,
    ) -> None:
        if not isinstance(n_actions, int) or n_actions < 2:
            raise ValueError(f"n_actions must be an int >= 2, got {n_actions!r}")
        self.config = WoLFPHCConfig(
            alpha=alpha,
            gamma=gamma,
            delta_win=delta_win,
            delta_lose=delta_lose,
            epsilon=epsilon,
            epsilon_decay=epsilon_decay,
            epsilon_min=epsilon_min,
            trace_lambda=trace_lambda,
        )
        self.n_actions = n_actions
        self.epsilon = epsilon
        self.episodes = 0
        self._rng = random.Random(seed)
        self._row: dict[State, int] = {}
        self._states: list[State] = []
        self._q: list[list[float]] = []
        self._pi: list[list[float]] = []
        self._pibar: list[list[float]] = []
        self._count: list[int] = []
        self._trace: dict[tuple[int, int], float] = {}
        # replicated runs: the traces of replicas 1, 2, ... (replica 0's is _trace)
        self._slot_traces: dict[int, dict[tuple[int, int], float]] = {}
        self.prior: Callable[[State], Sequence[float]] | None = None
        self._set_constants()

    @classmethod
    def from_config(cls, n_actions: int, config: WoLFPHCConfig, seed: int | None = None) -> WoLFPHC:
        return cls(n_actions, seed=seed, **asdict(config))

    def _set_constants(self) -> None:
        c = self.config
        self._alpha, self._gamma = c.alpha, c.gamma
        self._keep = 1.0 - c.alpha
        self._uniform = 1.0 / self.n_actions
        self._step_win = c.delta_win / (self.n_actions - 1)
        self._step_lose = c.delta_lose / (self.n_actions - 1)
        self._actions = range(self.n_actions)
        self._lambda = c.trace_lambda
        self._decay = c.gamma * c.trace_lambda  # a trace's factor per step

    # -- acting -----------------------------------------------------------------------------
    def act(self, state: State) -> int:
        """Explore with probability epsilon, otherwise sample pi(state, .)."""
        rng = self._rng
        if rng.random() < self.epsilon:
            return rng.randrange(self.n_actions)
        r = self._row.get(state)
        if r is None:
            return rng.randrange(self.n_actions)
        u = rng.random()
        pi = self._pi[r]
        acc = 0.0
        for a in self._actions:
            acc += pi[a]
            if u < acc:
                return a
        return self.n_actions - 1  # u landed in the rounding gap at the top

    def greedy_action(self, state: State) -> int:
        """argmax_a Q(state, a) (eq. 26); ties go to the likelier action under pi, then the
        lowest index.  Unvisited states give action 0 (use :meth:`has_state` to tell)."""
        r = self._row.get(state)
        if r is None:
            return 0
        q, pi = self._q[r], self._pi[r]
        return max(self._actions, key=lambda a: (q[a], pi[a], -a))

    # -- learning ---------------------------------------------------------------------------
    def update(
        self,
        state: State,
        action: int,
        reward: float,
        next_state: State,
        done: bool,
        slot: int = 0,
    ) -> None:
        """One step of eqs. 11-15 for the transition (state, action, reward, next_state).

        ``done`` means the episode terminated at ``next_state`` (no bootstrap).  For a time-limit
        truncation pass ``done=False``.  ``slot``: the replica the transition comes from (a
        replicated run interleaves the episodes of its replicas; each has its own eligibility
        trace, the tables are shared).
        """
        if not 0 <= action < self.n_actions:
            raise ValueError(f"action {action!r} outside 0..{self.n_actions - 1}")
        r = self._row.get(state)
        if r is None:
            r = self._add(state)
        q = self._q[r]
        if done:
            target = reward
        else:
            rn = self._row.get(next_state)
            target = reward + self._gamma * (max(self._q[rn]) if rn is not None else 0.0)
        trace = self._trace if slot == 0 else self._slot_traces.setdefault(slot, {})
        if trace or self._lambda > 0.0:
            self._traced_q_update(r, action, target, trace)
        else:
            q[action] = self._keep * q[action] + self._alpha * target  # eq. 11
        self._move_policy(r)
        if done:
            trace.clear()

    def _traced_q_update(self, r: int, action: int, target: float, trace: dict) -> None:
        """eq. 11 with a replacing eligibility trace: every recently visited pair moves by
        alpha * e * TD error, the current one exactly as eq. 11."""
        q = self._q[r]
        td = target - q[action]
        for a in self._actions:  # replacing traces: the state's other actions are reset
            trace.pop((r, a), None)
        decay, alpha = self._decay, self._alpha
        dead = []
        qs = self._q
        for key, e in trace.items():
            row, a = key
            qs[row][a] += alpha * e * td
            e *= decay
            if e < _TRACE_FLOOR:
                dead.append(key)
            else:
                trace[key] = e
        for key in dead:
            del trace[key]
        q[action] = self._keep * q[action] + alpha * target
        if decay >= _TRACE_FLOOR:
            trace[(r, action)] = decay

    def _move_policy(self, r: int) -> None:
        q, pi, pibar = self._q[r], self._pi[r], self._pibar[r]
        c = self._count[r] + 1
        self._count[r] = c
        inv = 1.0 / c
        ev = 0.0
        evbar = 0.0
        for a in self._actions:
            pibar[a] += (pi[a] - pibar[a]) * inv  # eq. 12
            ev += pi[a] * q[a]
            evbar += pibar[a] * q[a]
        step = self._step_win if ev > evbar else self._step_lose  # eq. 15
        qmax = max(q)
        if q.count(qmax) == 1:
            b = q.index(qmax)
        else:
            best = [a for a in self._actions if q[a] == qmax]
            b = best[self._rng.randrange(len(best))]
        moved = 0.0
        for a in self._actions:  # eqs. 13-14
            if a != b:
                p = pi[a]
                d = p if p < step else step
                pi[a] = p - d
                moved += d
        pi[b] += moved

    def _add(self, state: State) -> int:
        r = len(self._states)
        self._row[state] = r
        self._states.append(state)
        prior = self.prior
        self._q.append([float(v) for v in prior(state)] if prior else [0.0] * self.n_actions)
        self._pi.append([self._uniform] * self.n_actions)
        self._pibar.append([self._uniform] * self.n_actions)
        self._count.append(0)
        return r

    def end_episode(self, slot: int = 0) -> None:
        """Close an episode (of replica ``slot``): clear its trace, decay epsilon (the
        per-episode reading of lambda; every finished episode decays it, whichever replica
        played it)."""
        if slot == 0:
            self._trace.clear()
        else:
            self._slot_traces.pop(slot, None)
        self.episodes += 1
        c = self.config
        self.epsilon = max(c.epsilon_min, self.epsilon * c.epsilon_decay)

    # -- inspection -------------------------------------------------------------------------
    def has_state(self, state: State) -> bool:
        return state in self._row

    def q_values(self, state: State) -> np.ndarray:
        r = self._row.get(state)
        return np.array(self._q[r] if r is not None else [0.0] * self.n_actions)

    def policy(self, state: State) -> np.ndarray:
        r = self._row.get(state)
        return np.array(self._pi[r] if r is not None else [self._uniform] * self.n_actions)

    def average_policy(self, state: State) -> np.ndarray:
        r = self._row.get(state)
        return np.array(self._pibar[r] if r is not None else [self._uniform] * self.n_actions)

    def visits(self, state: State) -> int:
        """C(s): how many updates were made at ``state``."""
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
        return {
            "q": np.array(self._q, dtype=np.float64).reshape(shape),
            "pi": np.array(self._pi, dtype=np.float64).reshape(shape),
            "pi_bar": np.array(self._pibar, dtype=np.float64).reshape(shape),
            "visits": np.array(self._count, dtype=np.int64),
        }

    # -- snapshots --------------------------------------------------------------------------
    def to_snapshot(self) -> bytes:
        """Everything needed to resume this learner exactly, as versioned msgpack bytes.
        Replicated runs take snapshots between episodes, where every replica's trace is
        empty (ValueError otherwise: replica traces are not part of the format)."""
        if any(self._slot_traces.values()):
            raise ValueError("a replica's episode is in progress: snapshots are taken between")
        trace = sorted(self._trace.items())
        return pack_snapshot(
            n_actions=self.n_actions,
            config=asdict(self.config),
            epsilon=self.epsilon,
            episodes=self.episodes,
            states=self._states,
            tables=self.tables(),
            trace=trace,
            rng_state=self._rng.getstate(),
        )

    @classmethod
    def from_snapshot(cls, data: bytes) -> WoLFPHC:
        """Rebuild a learner from :meth:`to_snapshot` bytes; SnapshotError if they are not a
        valid snapshot of this format (``learner.load_learner`` reads any learner's)."""
        snap = unpack_snapshot(data, FORMAT)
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
        learner._q = snap.tables["q"].tolist()
        learner._pi = snap.tables["pi"].tolist()
        learner._pibar = snap.tables["pi_bar"].tolist()
        learner._count = snap.tables["visits"].tolist()
        n = len(learner._states)
        learner._trace = {}
        for row, a, e in snap.trace:
            if not (0 <= row < n and 0 <= a < snap.n_actions):
                raise SnapshotError("snapshot trace refers to a missing state or action")
            learner._trace[(row, a)] = e
        try:
            learner._rng.setstate(snap.rng_state)
        except (TypeError, ValueError) as exc:
            raise SnapshotError(f"snapshot generator state is invalid: {exc}") from exc
        return learner
