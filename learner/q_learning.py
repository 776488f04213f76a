"""Independent Q-learning of one agent, acting epsilon-greedily.

Watkins and Dayan 1992, "Q-learning" (Machine Learning 8), run by each agent on its own
actions as if its teammates were part of the environment: the "independent learners" of
Claus and Boutilier 1998, "The dynamics of reinforcement learning in cooperative multiagent
systems" (AAAI), the baseline multi-agent learners are compared with.  Read top to bottom,
one update at state s after action a, reward r and next state s':

* delta = r + gamma max_a' Q(s',a') - Q(s,a)   (delta = r - Q(s,a) when the episode
  terminated at s');
* Q(s,a) <- Q(s,a) + alpha delta   (eq. 11 here, written (1 - alpha) Q(s,a) + alpha (r + ...)).

Acting: with probability epsilon a uniformly random action, otherwise argmax_a Q(s,a), ties
broken uniformly at random with the learner's own generator (a state without a row: every
action ties).  :meth:`QLearner.policy` is that epsilon-greedy distribution;
:meth:`QLearner.greedy_action` (eq. 26) breaks ties by the lowest index (the tied actions are
equally likely under the policy).  ``epsilon_decay``, ``epsilon_min`` and ``trace_lambda``
(naive Q(lambda), replacing traces) are those of ``learner.wolf_phc``; storage and snapshots
(format ``wolfpack.q``: tables q, visits) are ``learner.tabular``'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from learner.base import State
from learner.tabular import TabularLearner, check_common


@dataclass(frozen=True)
class QConfig:
    """Hyper-parameters of Q-learning; the defaults are the grid task's Table 1."""

    alpha: float = 0.1
    gamma: float = 0.98
    epsilon: float = 0.7
    epsilon_decay: float = 0.5
    epsilon_min: float = 0.0
    trace_lambda: float = 0.0

    def __post_init__(self) -> None:
        check_common(self)


class QLearner(TabularLearner):
    """A tabular, epsilon-greedy Q-learner over ``n_actions`` discrete actions (keywords: the
    fields of :class:`QConfig`)."""

    Config = QConfig
    FORMAT = "wolfpack.q"

    # -- acting -----------------------------------------------------------------------------
    def act(self, state: State) -> int:
        """Explore with probability epsilon, otherwise a greedy action (ties at random)."""
        rng = self._rng
        if rng.random() < self.epsilon:
            return rng.randrange(self.n_actions)
        r = self._row.get(state)
        if r is None:
            return rng.randrange(self.n_actions)
        return self._argmax_at_random(self._q[r])

    def greedy_action(self, state: State) -> int:
        """argmax_a Q(state, a) (eq. 26), ties to the lowest index; 0 at an unvisited
        state."""
        r = self._row.get(state)
        if r is None:
            return 0
        q = self._q[r]
        return q.index(max(q))

    def policy(self, state: State) -> np.ndarray:
        """The epsilon-greedy distribution :meth:`act` samples: epsilon / |A| for every
        action, plus (1 - epsilon) / k for each of the k actions of largest Q."""
        q = self.q_values(state)
        best = q == q.max()
        return self.epsilon / self.n_actions + (1.0 - self.epsilon) * best / best.sum()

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
        """Q(s,a) <- Q(s,a) + alpha delta (with a trace: every traced pair too)."""
        self._check_action(action)
        r = self._row_of(state)
        target = reward if done else reward + self._gamma * self._max_q(next_state)
        alpha = self.config.alpha
        self._td(r, action, target, alpha, alpha, slot)
        self._count[r] += 1
        if done:
            self._end_trace(slot)
