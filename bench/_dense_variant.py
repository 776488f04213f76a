"""Dense-storage variants of :class:`learner.wolf_phc.WoLFPHC`, for the throughput benchmark only.

The real learner keeps a dict ``state -> row`` and appends a row the first time a state is
updated.  These variants preallocate a row for every state of the observation space
(``n_states = observation_space.size``) and use the integer state itself as the row, so
there is no dict lookup and no row creation while training:

* :class:`DenseListWoLFPHC`: Q, pi and pi_bar as preallocated lists of lists; the policy
  move (eqs. 12-15) is the base class's own ``_move_policy``, called with row = state.
* :class:`DenseNumpyWoLFPHC`: Q, pi and pi_bar as ``(n_states, n_actions)`` float64 arrays,
  the per-row arithmetic vectorised with numpy.

Both draw from the learner's generator exactly as the sparse learner does (an unvisited
state, C(s) = 0, is acted on with a uniform ``randrange``), so with the same seed they are
meant to follow the same trajectory as the sparse learner; the benchmark checks that.

Only what training uses is supported: ``act``, ``update``, ``end_episode`` (inherited),
``n_states`` and a few read-only queries.  Eligibility traces (``trace_lambda > 0``) and
snapshots are not.  This module reaches into the base class's private attributes on
purpose, so it tracks the real learner's arithmetic; it is not part of the library.
"""

from __future__ import annotations

import abc
from dataclasses import asdict

import numpy as np

from learner.wolf_phc import WoLFPHC, WoLFPHCConfig


class DenseVariantLimit(RuntimeError):
    """What the benchmark-only dense variants deliberately leave out (they only train)."""


class _DenseBase(WoLFPHC, abc.ABC):
    def __init__(self, n_actions: int, *, n_states: int, **kwargs) -> None:
        super().__init__(n_actions, **kwargs)
        if self.config.trace_lambda > 0.0:
            raise DenseVariantLimit("the dense benchmark variants do not support traces")
        if n_states < 1:
            raise ValueError(f"n_states must be >= 1, got {n_states}")
        self.size = n_states
        self._allocate(n_states)

    @abc.abstractmethod
    def _allocate(self, n_states: int) -> None:
        """Preallocate the tables for ``n_states`` rows."""

    @classmethod
    def from_config(  # type: ignore[override]
        cls, n_actions: int, config: WoLFPHCConfig, seed: int | None = None, *, n_states: int
    ) -> _DenseBase:
        return cls(n_actions, n_states=n_states, seed=seed, **asdict(config))

    # -- read-only queries (row = state) ------------------------------------------------------
    def has_state(self, state: int) -> bool:
        return bool(self._count[state])

    def visits(self, state: int) -> int:
        return int(self._count[state])

    @property
    def n_states(self) -> int:
        """Visited states (C(s) > 0), comparable with the sparse learner's row count."""
        return int(np.count_nonzero(np.asarray(self._count)))

    def greedy_action(self, state: int) -> int:
        if not self._count[state]:
            return 0
        q, pi = self._q[state], self._pi[state]
        return max(self._actions, key=lambda a: (q[a], pi[a], -a))

    # -- left out: the benchmark only trains ------------------------------------------------
    def states(self):
        raise DenseVariantLimit("dense benchmark variant: no state listing")

    def tables(self):
        raise DenseVariantLimit("dense benchmark variant: no table export")

    def to_snapshot(self) -> bytes:
        raise DenseVariantLimit("dense benchmark variant: no snapshots")


class DenseListWoLFPHC(_DenseBase):
    """Preallocated lists of lists indexed by the state."""

    def _allocate(self, n_states: int) -> None:
        n, u = self.n_actions, self._uniform
        self._q = [[0.0] * n for _ in range(n_states)]
        self._pi = [[u] * n for _ in range(n_states)]
        self._pibar = [[u] * n for _ in range(n_states)]
        self._count = [0] * n_states

    def act(self, state: int) -> int:
        rng = self._rng
        if rng.random() < self.epsilon or not self._count[state]:
            return rng.randrange(self.n_actions)
        u = rng.random()
        pi = self._pi[state]
        acc = 0.0
        for a in self._actions:
            acc += pi[a]
            if u < acc:
                return a
        return self.n_actions - 1

    def update(self, state: int, action: int, reward: float, next_state: int, done: bool) -> None:
        if not 0 <= action < self.n_actions:
            raise ValueError(f"action {action!r} outside 0..{self.n_actions - 1}")
        q = self._q[state]
        target = reward if done else reward + self._gamma * max(self._q[next_state])
        q[action] = self._keep * q[action] + self._alpha * target  # eq. 11
        self._move_policy(state)  # the base class's eqs. 12-15, row = state


class DenseNumpyWoLFPHC(_DenseBase):
    """Preallocated float64 arrays indexed by the state, row arithmetic vectorised."""

    def _allocate(self, n_states: int) -> None:
        shape = (n_states, self.n_actions)
        self._q = np.zeros(shape)
        self._pi = np.full(shape, self._uniform)
        self._pibar = np.full(shape, self._uniform)
        self._count = np.zeros(n_states, dtype=np.int64)

    def act(self, state: int) -> int:
        rng = self._rng
        if rng.random() < self.epsilon or not self._count[state]:
            return rng.randrange(self.n_actions)
        u = rng.random()
        # cumsum adds left to right like the sparse learner's loop; first a with u < acc[a]
        a = int(np.searchsorted(np.cumsum(self._pi[state]), u, side="right"))
        return a if a < self.n_actions else self.n_actions - 1

    def update(self, state: int, action: int, reward: float, next_state: int, done: bool) -> None:
        if not 0 <= action < self.n_actions:
            raise ValueError(f"action {action!r} outside 0..{self.n_actions - 1}")
        q = self._q[state]
        target = reward if done else reward + self._gamma * float(self._q[next_state].max())
        q[action] = self._keep * q[action] + self._alpha * target  # eq. 11
        self._move_policy(state)

    def _move_policy(self, r: int) -> None:
        q, pi, pibar = self._q[r], self._pi[r], self._pibar[r]
        c = int(self._count[r]) + 1
        self._count[r] = c
        pibar += (pi - pibar) * (1.0 / c)  # eq. 12
        ev = float((pi * q).sum())
        evbar = float((pibar * q).sum())
        step = self._step_win if ev > evbar else self._step_lose  # eq. 15
        best = np.flatnonzero(q == q.max())
        b = int(best[0]) if len(best) == 1 else int(best[self._rng.randrange(len(best))])
        d = np.minimum(pi, step)  # eqs. 13-14
        d[b] = 0.0
        pi -= d
        pi[b] += float(d.sum())
