"""One robot's decision loop: observe, learn, act, snapshot (paper section 3.4, steps 1-7).

:class:`Robot` knows nothing of how observations arrive: the in-process trainer calls it
directly, the agent process calls it from the bus.  It turns each observation into a
tabular state with the world's observation space (a bijective index), feeds the previous
transition to its learner and picks the next action.

When a robot acts greedily (evaluation, deployment) on a state its Q-table never visited it
asks its ``fallback`` policy, the seam where the approximator service plugs in.  With
``ask="uninformed"`` it also asks where the state was visited but its Q row is still
constant (no reward has reached it, so the greedy action would only break a tie).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from learner.base import Learner
from world.spaces import MultiDiscrete

Fallback = Callable[[Sequence[int]], int | None]
ASK = ("unvisited", "uninformed")


class Robot:
    """A learning robot: ``observe`` each observation of its episode, get its next action."""

    def __init__(
        self,
        agent_id: int,
        learner: Learner,
        space: MultiDiscrete,
        *,
        fallback: Fallback | None = None,
        ask: str = "unvisited",
    ) -> None:
        if ask not in ASK:
            raise ValueError(f"ask must be one of {ASK}, got {ask!r}")
        self.agent_id = agent_id
        self.ask = ask
        self.learner = learner
        self.space = space
        self.fallback = fallback
        # per lane: the (state, action) awaiting its outcome; the updates decide() left
        self._prevs: list[tuple[int, int] | None] = []
        self._deferred: list[tuple[int, int, float, int, int]] = []

    def observe(
        self,
        observation: Sequence[int],
        reward: float,
        terminated: bool,
        truncated: bool,
    ) -> int | None:
        """One world, one step: learn from the step that led to ``observation`` and return the
        next action, or None when the episode is over (``terminated``: delivered, no
        bootstrap; ``truncated``: time limit, bootstrap from the last state).  A one-lane
        :meth:`decide` followed by :meth:`learn`, for library use and simple drivers.

        ``reward`` is the reward of the step into ``observation`` (ignored on the first
        observation of an episode).  ValueError, before anything is learned, if
        ``observation`` lies outside the robot's observation space.
        """
        state = self.space.index(observation)
        action = self.decide((state,), (reward,), (terminated,), (truncated,))[0]
        self.learn()
        return action

    def decide(
        self,
        states: Sequence[int | None],
        rewards: Sequence[float],
        terminated: Sequence[bool],
        truncated: Sequence[bool],
    ) -> list[int | None]:
        """The next action in every lane of a tick (entry r of each argument is lane r;
        state None: the lane is idle this tick, answered None).  Lanes are taken in order,
        each with its own pending step and eligibility trace (``slot`` r of the learner) and
        the shared tables.

        The update at (s, a, r, s') moves Q(s, a), pi(s) and pi_bar(s) (eqs. 11-15) and, with a
        trace, other Q values; acting at s' reads only pi(s') and epsilon.  So the update is
        left for :meth:`learn` unless s' == s, or the episode ended (then it must precede
        ``end_episode``): an agent process sends its actions first and learns while the
        world steps.  Left updates are applied in lane order, so an action may be drawn from
        tables that miss this tick's left updates of lower lanes (never its own lane's).
        In-process and distributed runs both call decide then learn, so the learner draws
        its random numbers in the same order in both.
        """
        prevs = self._prevs
        if len(prevs) != len(states):
            if any(p is not None for p in prevs):
                raise ValueError(f"{len(states)} lanes, this robot plays {len(prevs)}")
            prevs = self._prevs = [None] * len(states)
        learner = self.learner
        actions: list[int | None] = []
        append = actions.append
        r = -1  # lane r (no enumerate/zip: building the iterator costs more than a lane)
        for state in states:
            r += 1
            if state is None:
                append(None)
                continue
            term, trunc = terminated[r], truncated[r]
            prev = prevs[r]
            if prev is not None:
                s, a = prev
                if term or trunc or s == state:
                    learner.update(s, a, rewards[r], state, term, r)
                else:
                    self._deferred.append((s, a, rewards[r], state, r))
            if term or trunc:
                prevs[r] = None
                learner.end_episode(r)
                append(None)
                continue
            action = learner.act(state)
            prevs[r] = (state, action)
            append(action)
        return actions

    def learn(self) -> None:
        """Apply the updates :meth:`decide` left for later, if any (in lane order)."""
        if self._deferred:
            update = self.learner.update
            for s, a, reward, s2, r in self._deferred:
                update(s, a, reward, s2, False, r)
            self._deferred.clear()

    def knows(self, state: int) -> bool:
        """Whether the Q-table has learned anything at ``state`` (see ``ask``)."""
        if not self.learner.has_state(state):
            return False
        if self.ask == "unvisited":
            return True
        q = self.learner.q_values(state)
        return bool((q != q[0]).any())

    def greedy_action(self, observation: Sequence[int]) -> int:
        """The learned action for ``observation`` (eq. 26); the fallback answers states the
        Q-table does not know (:meth:`knows`), if one is set and it has an answer."""
        state = self.space.index(observation)
        if self.fallback is not None and not self.knows(state):
            action = self.fallback(observation)
            if action is not None:
                return action
        return self.learner.greedy_action(state)

    def snapshot(self) -> bytes:
        return self.learner.to_snapshot()

    def reset_to(self, learner: Learner) -> None:
        """Continue from ``learner`` at an episode boundary (a checkpoint): nothing of the
        episode in progress is kept."""
        self.learner = learner
        self._prevs = []
        self._deferred = []
