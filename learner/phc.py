"""Policy hill climbing (PHC) of one agent: WoLF-PHC's policy move with one step size.

Bowling and Veloso 2002, "Multiagent learning using a variable learning rate" (Artificial
Intelligence 136), their PHC algorithm.  Read top to bottom, one update at state s after action a,
reward r and next state s':

* Q(s,a) <- (1 - alpha) Q(s,a) + alpha (r + gamma max_a' Q(s',a'))   (eq. 11 here; no
  bootstrap when the episode terminated at s');
* pi(s,.) climbs towards the greedy action: every action a != argmax_a' Q(s,a') loses
  delta_sa = min(pi(s,a), delta / (|A| - 1)) and the greedy action gains what they lost
  (eqs. 13-14 here), so pi(s,.) stays a distribution.

That is WoLF-PHC (``learner.wolf_phc``) with delta_win = delta_lose = delta and no average
policy: no "win or learn fast".  Bowling and Veloso show that it need not converge in
self-play: in matching pennies and rock-paper-scissors its policies keep circling the mixed
equilibrium, where WoLF-PHC's spiral into it (tests/test_learners.py checks this).

Acting as in WoLF-PHC (eq. 10): with probability epsilon a uniformly random action, otherwise
a sample of pi(s,.).  Ties in argmax Q during the policy move are broken uniformly at random
with the learner's own generator; :meth:`PHC.greedy_action` (eq. 26) breaks them by pi, then
by index.  Storage, epsilon schedule, the optional eligibility trace (``trace_lambda``) and
snapshots (format ``wolfpack.phc``: tables q, pi, visits) are ``learner.tabular``'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from learner.base import State
from learner.tabular import TabularLearner, check_common


@dataclass(frozen=True)
class PHCConfig:
    """Hyper-parameters of PHC; the defaults are the grid task's Table 1 (delta: its
    delta_win)."""

    alpha: float = 0.1
    gamma: float = 0.98
    delta: float = 0.1
    epsilon: float = 0.7
    epsilon_decay: float = 0.5
    epsilon_min: float = 0.0
    trace_lambda: float = 0.0

    def __post_init__(self) -> None:
        check_common(self)
        if not 0.0 < self.delta <= 1.0:
            raise ValueError(f"delta must be in (0, 1], got {self.delta}")


class PHC(TabularLearner):
    """A tabular PHC learner over ``n_actions`` discrete actions (keywords: the fields of
    :class:`PHCConfig`)."""

    Config = PHCConfig
    FORMAT = "wolfpack.phc"

    def __init__(self, n_actions: int, *, seed: int | None = None, **hyper: float) -> None:
        super().__init__(n_actions, seed=seed, **hyper)
        self._pi = self._tables["pi"]
        self._step = self.config.delta / (n_actions - 1)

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
        acc = 0.0
        for a, p in enumerate(self._pi[r]):
            acc += p
            if u < acc:
                return a
        return self.n_actions - 1  # u landed in the rounding gap at the top

    def greedy_action(self, state: State) -> int:
        """argmax_a Q(state, a) (eq. 26); ties to the likelier action under pi, then the
        lowest index; 0 at an unvisited state."""
        r = self._row.get(state)
        if r is None:
            return 0
        q, pi = self._q[r], self._pi[r]
        return max(self._actions, key=lambda a: (q[a], pi[a], -a))

    def policy(self, state: State) -> np.ndarray:
        """pi(state, .) (uniform where unvisited)."""
        r = self._row.get(state)
        return np.array(self._pi[r] if r is not None else [self._uniform] * self.n_actions)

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
        """The Q step, then the policy climbs one step of delta towards the greedy action."""
        self._check_action(action)
        r = self._row_of(state)
        target = reward if done else reward + self._gamma * self._max_q(next_state)
        self._td(r, action, target, self.config.alpha, self.config.alpha, slot)
        self._count[r] += 1
        pi = self._pi[r]
        b = self._argmax_at_random(self._q[r])
        step = self._step
        moved = 0.0
        for a in self._actions:
            if a != b:
                d = min(pi[a], step)
                pi[a] -= d
                moved += d
        pi[b] += moved
        if done:
            self._end_trace(slot)
