"""What the rest of wolfpack uses of a learner: the :class:`Learner` interface.

One learner is one agent's decentralised, tabular learner over ``n_actions`` discrete
actions.  The robot (``agents.robot``, ``agents.policy``), the trainers and processes
(``deploy``), the approximator's training data and the viewer use a learner through these
members only; every kind of ``learner.registry`` provides them (WoLF-PHC, PHC, Q-learning,
hysteretic Q-learning).  States are ints or tuples of ints, stored sparsely: a state that was
never updated reads as Q = 0 and the learner's initial policy, and has no row.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterator, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

State = Hashable
Prior = Callable[[State], Sequence[float]]
"""A function of a state giving a new row its first Q values instead of zeros (e.g. an
approximator's Q-vector); set as ``learner.prior``, not part of snapshots."""


@runtime_checkable
class Learner(Protocol):
    """A tabular learner as the house uses it (``learner.registry`` builds and loads them)."""

    n_actions: int
    config: Any  # the kind's config dataclass (``learner.registry.KINDS``)
    epsilon: float  # the exploration probability now (decayed after every episode)
    episodes: int  # episodes ended (``end_episode`` calls)
    prior: Prior | None  # first Q values of a new row (None: zeros)

    def act(self, state: State) -> int:
        """The action to take at ``state`` while learning, drawn with the learner's own
        generator (exploration with probability ``epsilon``)."""
        ...

    def greedy_action(self, state: State) -> int:
        """argmax_a Q(state, a) (eq. 26), ties to the likelier action under
        :meth:`policy`, then to the lowest index; 0 at an unvisited state.  Draws nothing."""
        ...

    def update(
        self,
        state: State,
        action: int,
        reward: float,
        next_state: State,
        done: bool,
        slot: int = 0,
    ) -> None:
        """Learn from one transition; ``done``: the episode terminated at ``next_state`` (no
        bootstrap; a time limit passes False); ``slot``: the replica it comes from (each has
        its own eligibility trace, the tables are shared)."""
        ...

    def end_episode(self, slot: int = 0) -> None:
        """Close an episode of replica ``slot``: clear its trace, count it, decay epsilon."""
        ...

    def has_state(self, state: State) -> bool:
        """Whether ``state`` has a row (was ever updated)."""
        ...

    def q_values(self, state: State) -> np.ndarray:
        """Q(state, .), zeros where unvisited."""
        ...

    def policy(self, state: State) -> np.ndarray:
        """The distribution the learner acts from at ``state``: pi(state, .) for the policy
        learners (WoLF-PHC, PHC; ``act`` mixes epsilon on top), the epsilon-greedy one for
        the Q-learners."""
        ...

    def visits(self, state: State) -> int:
        """How many updates were made at ``state``."""
        ...

    @property
    def n_states(self) -> int:
        """How many states have a row."""
        ...

    def states(self) -> Iterator[State]:
        """The states with a row, in first-visit order (the row order of :meth:`tables`)."""
        ...

    def tables(self) -> dict[str, np.ndarray]:
        """Copies of the tables: ``q`` and the learner's own (``learner.snapshot.TABLES``),
        ``visits``; rows in :meth:`states` order."""
        ...

    def to_snapshot(self) -> bytes:
        """Everything needed to resume exactly, generator included (``learner.snapshot``);
        taken between episodes."""
        ...

    @classmethod
    def from_snapshot(cls, data: bytes) -> Learner:
        """The learner of :meth:`to_snapshot` bytes of this kind's format; SnapshotError
        otherwise (``learner.load_learner`` reads any kind's)."""
        ...
