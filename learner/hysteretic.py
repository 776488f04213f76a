"""Hysteretic Q-learning of one agent: independent Q-learning that is slow to believe bad news.

Matignon, Laurent and Le Fort-Piat 2007, "Hysteretic Q-learning: an algorithm for
decentralized reinforcement learning in cooperative multi-agent teams" (IROS).
In a cooperative team an agent's low reward is often a teammate's exploration, not its own
bad action; so Q values rise at one rate and fall at a smaller one.  Read top to bottom, one
update at state s after action a, reward r and next state s':

* delta = r + gamma max_a' Q(s',a') - Q(s,a)   (delta = r - Q(s,a) when the episode
  terminated at s');
* Q(s,a) <- Q(s,a) + alpha delta   if delta >= 0,
  Q(s,a) <- Q(s,a) + beta delta    otherwise, with 0 < beta < alpha.

With beta = alpha this is Q-learning (``learner.q_learning``); with beta = 0 it is the
"distributed Q-learning" of Lauer and Riedmiller 2000, which only ever raises Q.  Matignon et
al. report that hysteretic learners find the optimal joint action of the climbing and penalty
games (Claus and Boutilier 1998) where independent Q-learners mostly settle on a suboptimal
one (tests/test_learners.py checks the climbing game).

Acting, :meth:`policy` and :meth:`greedy_action` are Q-learning's (epsilon-greedy, ties at
random when acting, to the lowest index in eq. 26).  With ``trace_lambda`` > 0 (naive
Q(lambda), replacing traces, as in ``learner.wolf_phc``) every traced pair moves by
rate * e * delta with the rate the sign of this step's delta chose.  Snapshots: format
``wolfpack.hysteretic`` (tables q, visits).
"""

from __future__ import annotations

from dataclasses import dataclass

from learner.base import State
from learner.q_learning import QLearner
from learner.tabular import check_common


@dataclass(frozen=True)
class HystereticConfig:
    """Hyper-parameters of hysteretic Q-learning: Table 1's, and beta (Matignon et al.'s
    climbing-game value)."""

    alpha: float = 0.1
    beta: float = 0.01
    gamma: float = 0.98
    epsilon: float = 0.7
    epsilon_decay: float = 0.5
    epsilon_min: float = 0.0
    trace_lambda: float = 0.0

    def __post_init__(self) -> None:
        check_common(self)
        if not 0.0 <= self.beta < self.alpha:
            raise ValueError(
                f"beta must be in [0, alpha) = [0, {self.alpha}), got {self.beta} "
                "(beta = alpha is plain Q-learning: kind = 'q')"
            )


class HystereticQLearner(QLearner):
    """A tabular hysteretic Q-learner over ``n_actions`` discrete actions (keywords: the
    fields of :class:`HystereticConfig`); it acts as :class:`QLearner` does."""

    Config = HystereticConfig
    FORMAT = "wolfpack.hysteretic"

    def update(
        self,
        state: State,
        action: int,
        reward: float,
        next_state: State,
        done: bool,
        slot: int = 0,
    ) -> None:
        """Q(s,a) <- Q(s,a) + (alpha if delta >= 0 else beta) delta."""
        self._check_action(action)
        r = self._row_of(state)
        target = reward if done else reward + self._gamma * self._max_q(next_state)
        self._td(r, action, target, self.config.alpha, self.config.beta, slot)
        self._count[r] += 1
        if done:
            self._end_trace(slot)
