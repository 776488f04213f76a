"""How a trained robot picks its action in an evaluation: the evaluation policy, by name.

* ``greedy``: eq. 26, argmax_a Q(s, a) (:class:`agents.policy.Greedy` as it is);
* ``sample``: a sample of the learned policy pi(s, .), eq. 10 with epsilon 0 (an unvisited
  state's pi is uniform); where the table does not know the state and the pass has an
  approximator, the approximator's answer, as with greedy;
* ``epsilon-greedy`` (``epsilon-greedy:0.1``: epsilon given; else the evaluation's, 0.05 by
  default): with probability epsilon a uniformly random action, otherwise greedy's.

Randomness is the evaluation's own, never the learner's: every robot draws from a generator
seeded by the run seed, the robot and the index of the start it plays
(:func:`choice_generator`), made afresh at each episode's first step, so an evaluation is
the same whatever the lanes, the order of the starts or the process that plays it (in
process or an agent process over the bus), and every method's pass meets the same draws.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CHOICES = ("greedy", "sample", "epsilon-greedy")
DEFAULT_EPSILON = 0.05


@dataclass(frozen=True)
class Choice:
    """An evaluation policy: ``name`` one of :data:`CHOICES`, ``epsilon`` for epsilon-greedy."""

    name: str = "greedy"
    epsilon: float = 0.0

    def __post_init__(self) -> None:
        if self.name not in CHOICES:
            raise ValueError(f"evaluation policy {self.name!r}: one of {', '.join(CHOICES)}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")

    @property
    def label(self) -> str:
        """The name as tables show it (``epsilon-greedy:0.05``)."""
        return f"{self.name}:{self.epsilon:g}" if self.name == "epsilon-greedy" else self.name


def parse_choice(text: str, epsilon: float = DEFAULT_EPSILON) -> Choice:
    """``greedy``, ``sample``, ``epsilon-greedy`` (with ``epsilon``) or ``epsilon-greedy:E``."""
    if not isinstance(text, str):
        raise TypeError(f"an evaluation policy is a name, got {text!r}")
    name, sep, value = text.partition(":")
    if name != "epsilon-greedy":
        if sep:
            raise ValueError(f"evaluation policy {text!r}: only epsilon-greedy takes a value")
        return Choice(name)
    if sep:
        try:
            epsilon = float(value)
        except ValueError:
            raise ValueError(
                f"evaluation policy {text!r}: epsilon {value!r} is not a number"
            ) from None
    return Choice(name, float(epsilon))


def choice_generator(seed: int, agent_id: int, start: int) -> np.random.Generator:
    """The generator of robot ``agent_id`` for the evaluation episode from start ``start``
    (its index in the start set) of a run with seed ``seed``.  A role tag sits before the
    indices, so no two of them are read as the same entropy (numpy drops trailing zero
    words: ``[s, 0]`` and ``[s]`` seed alike)."""
    tag = zlib.crc32(b"evaluation-choice")
    return np.random.default_rng(np.random.SeedSequence([tag, seed, agent_id, start]))


def sample_pi(pi: Sequence[float], u: float) -> int:
    """The action of ``pi`` that ``u`` in [0, 1) falls on (cumulative, in action order)."""
    acc = 0.0
    for a, p in enumerate(pi):
        acc += p
        if u < acc:
            return a
    return len(pi) - 1  # u landed in the rounding gap at the top


class Choosing:
    """An evaluation policy (:class:`Choice`) over :class:`agents.policy.Greedy`: the greedy
    pass decides (the approximator's asks, failures, escape and all), then each lane's action
    is the choice's.  ``seed``: the run seed (:func:`choice_generator`)."""

    def __init__(self, greedy, choice: Choice, seed: int) -> None:
        self.greedy = greedy
        self.robot = greedy.robot
        self.choice = choice
        self.seed = seed
        self._draws: dict[int, tuple[int, np.random.Generator]] = {}  # lane: (start, generator)

    def _generator(self, lane: int, start: int, step: int) -> np.random.Generator:
        got = self._draws.get(lane)
        if got is None or got[0] != start or step == 0:
            got = self._draws[lane] = (
                start,
                choice_generator(self.seed, self.robot.agent_id, start),
            )
        return got[1]

    def decide(self, views: Any, states: Sequence[int | None]):
        """``views``: the tick's views of this robot (``episode``: each lane's start index,
        ``step``, ``method``), as :class:`agents.policy.Greedy` takes them."""
        actions, answered, failures = self.greedy.decide(views, states)
        name = self.choice.name
        if name == "greedy":
            return actions, answered, failures
        robot = self.robot
        learner = robot.learner
        asks = self.greedy.asks
        ask = asks.get(views.method) if views.method is not None else None
        for r, a in enumerate(actions):
            if a is None:
                continue
            rng = self._generator(r, views.episode[r], views.step[r])
            s = states[r]
            if name == "sample":
                if ask is not None and not robot.knows(s):
                    continue  # the approximator's answer (or the table's, if it failed)
                actions[r] = sample_pi(learner.policy(s), rng.random())
            elif rng.random() < self.choice.epsilon:
                actions[r] = int(rng.integers(learner.n_actions))
        return actions, answered, failures

    def after(self) -> None:
        self.greedy.after()


def evaluation_policy(greedy, choice: Choice | None, seed: int):
    """``greedy`` itself for the greedy choice (or None), else :class:`Choosing` over it."""
    if choice is None or choice.name == "greedy":
        return greedy
    return Choosing(greedy, choice, seed)
