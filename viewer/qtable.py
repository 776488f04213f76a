"""An agent's Q-table as the viewer reads it from a snapshot: the lookups a value map needs
(visited?, Q values, the greedy action of eq. 26), without rebuilding a learner (which turns
every table into Python lists: about four times the work, for every snapshot)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from learner.snapshot import unpack_snapshot


class QValues(Protocol):
    """What a value map reads of a Q-table (a :class:`QTable`, or a live learner)."""

    n_states: int
    epsilon: float

    def has_state(self, state) -> bool: ...
    def q_values(self, state) -> np.ndarray: ...
    def greedy_action(self, state) -> int: ...


class QTable:
    """Read-only view of a learner's snapshot (``learner.snapshot``, any kind's format)."""

    def __init__(self, data: bytes) -> None:
        snap = unpack_snapshot(data)  # SnapshotError if the bytes are not a valid snapshot
        self.n_actions = snap.n_actions
        self.n_states = len(snap.states)
        self.epsilon = snap.epsilon
        self.episodes = snap.episodes
        self._rows = {s: i for i, s in enumerate(snap.states)}
        self._q = snap.tables["q"]
        self._pi = snap.tables.get("pi")  # None: a Q-learner's (no policy table)

    def has_state(self, state) -> bool:
        return state in self._rows

    def q_values(self, state) -> np.ndarray:
        return self._q[self._rows[state]]

    def greedy_action(self, state) -> int:
        """As the learner's ``greedy_action``: argmax Q, ties to the likelier action under
        pi (where the learner has one), then to the lowest index; 0 for an unvisited state."""
        r = self._rows.get(state)
        if r is None:
            return 0
        q = self._q[r].tolist()
        if self._pi is None:
            return q.index(max(q))
        pi = self._pi[r].tolist()
        return max(range(self.n_actions), key=lambda a: (q[a], pi[a], -a))
