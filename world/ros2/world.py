"""``[world] kind = "ros2"``: the arena's task (section 4.2, eq. 25) played by robots reached over
ROS 2 (:mod:`world.ros2.link`), behind the same :class:`world.base.World` interface, so that
the world server, agents, learning, snapshots, approximator, recovery and viewer do not know
where the physics are.

Each step sends each robot its action as a velocity command for the action's period (50 mm
forward, 25 degree turns, stand: :func:`world.ros2.contract.action_twist`; a holding robot
stands until every robot holds, the arena's rule), waits for the step's readings and builds
eq. 25's observation from them with the arena's binning functions
(:mod:`world.ros2.observe`).  Grasps and collisions come from the robots' grasp and bumper
topics, delivery from the box's pose, rewards from those (grasp 1, delivery 10, collision
``collision_reward``), as :class:`world.arena.Arena` gives them.  Starts are chosen as the
arena chooses them (its generator, seeded from the run's seed and the episode) and sent to
the sim's reset.

Its ``kind`` is the arena's ("arena"): the same task, scene and frames, which viewers and the
evaluation read alike; the spec's ``[world] kind = "ros2"`` says where the physics are.

``clock = "sync"``: the robots are the synchronous sim's, one step per command (a learner over
ROS 2 is then as fast and as deterministic as the machine allows); ``"real"``: real robots or
the real-time sim, each action timed on the wall clock.  A reading that does not come within
``timeout`` seconds, or is NaN/inf or out of range, stops every robot (zero Twist), is counted
in :attr:`faults` and raised as a :class:`~world.ros2.contract.ReadingError` naming its topic.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

from world.arena import ACTION_NAMES as ARENA_ACTIONS
from world.arena import (
    COLLISION,
    DELIVERY_REWARD,
    GRASP_REWARD,
    MIX_TESTS_SHARE,
    N_ACTIONS,
    STAND,
    START_CLEARANCE,
    SUBSTEPS,
    Arena,
    ArenaLayout,
)
from world.base import DELIVERED, STEP_LIMIT, Observation, Start, StepResult, World
from world.ros2.contract import NAMESPACE, ReadingError, Topics, action_period, action_twist
from world.ros2.observe import StepReadings, in_goal, observations, rows
from world.shaping import arena_potential

log = logging.getLogger("wolfpack.ros2")

CLOCKS = ("sync", "real")
TIMEOUT = 5.0
# One link per team of robots in a process: every world of the process that plays on them
# (training's and the in-process greedy check's, say) shares its node, its queues and, in
# synchronous mode, its count of the sim's rounds.
_LINKS: dict[tuple, object] = {}


class Ros2World(World):
    """The arena's task on ROS 2 robots (see the module docstring).  Nothing is connected
    until the first :meth:`reset`: building one to read its spaces, scene or starts costs
    no ROS 2 traffic."""

    kind = "arena"
    n_actions = N_ACTIONS
    action_names = ARENA_ACTIONS

    def __init__(
        self,
        layout: ArenaLayout,
        n_agents: int = 2,
        max_steps: int = 2000,
        *,
        observation: str = "joint",
        starts: str = "random",
        substeps: int = SUBSTEPS,
        collision_reward: float = 0.0,
        start_clearance: float = START_CLEARANCE,
        tests_share: float = MIX_TESTS_SHARE,
        seed: int = 0,
        clock: str = "sync",
        namespace: str = NAMESPACE,
        timeout: float = TIMEOUT,
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, not {clock!r}")
        # the room the robots are in: starts, spaces, scene and evaluation sets (its physics
        # never run; the robots' do)
        self.model = Arena(layout, n_agents, max_steps, observation=observation, starts=starts,
                           substeps=substeps, collision_reward=collision_reward,
                           start_clearance=start_clearance, tests_share=tests_share,
                           seed=seed)  # fmt: skip
        self.layout, self.n_agents, self.max_steps = layout, n_agents, max_steps
        self.observation_mode, self.substeps = observation, substeps
        self.collision_reward = float(collision_reward)
        self.state_space = self.model.state_space
        self.observation_space = self.model.observation_space
        self.clock, self.topics, self.timeout = clock, Topics(namespace), float(timeout)
        self.period = action_period(substeps)
        tx0, tx1, ty0, ty1 = layout.target
        self._box_size = (tx1 - tx0, ty1 - ty0)
        self._link = None
        self._start: Start = ()
        self._t = 0
        self._done = True
        self._outcome: str | None = None
        self._last: StepReadings | None = None
        self._joint: Observation = ()
        self._obs: tuple[Observation, ...] = ()
        self._held = [False] * n_agents
        self._dists: list[float] = []
        self._rows: list[list[int]] = []

    # -- the robots --------------------------------------------------------------------------
    @property
    def faults(self) -> Counter:
        """(topic, reason) -> how many readings could not be used."""
        return self._link.faults if self._link is not None else Counter()

    def _connected(self):
        if self._link is None:
            from world.ros2.link import Link

            key = (self.topics, self.n_agents, self.clock, self.substeps)
            link = _LINKS.get(key)
            if link is None or not link.open:
                link = _LINKS[key] = Link(self.topics, self.n_agents, self.layout.width,
                                          self.layout.height, sync=self.clock == "sync",
                                          timeout=self.timeout,
                                          period_ns=round(self.period * 1e9))  # fmt: skip
            link.users += 1
            self._link = link
        try:
            self._link.wait_for_robots()
        except ReadingError:
            self._link.stop()
            raise
        return self._link

    def _now_ns(self) -> int:
        return self._link.node.get_clock().now().nanoseconds if self.clock == "real" else 0

    def _read(self, link, not_before: int = 0, first_start=None) -> StepReadings:
        try:
            if first_start is not None:
                return link.first_reset(first_start, not_before)
            return link.readings(not_before)
        except ReadingError as exc:
            link.stop()
            self._done = True
            counts = {f"{t} {r}": n for (t, r), n in link.faults.items()}
            log.error("%s: every robot stopped (faults so far: %s)", exc, counts)
            raise

    def close(self) -> None:
        """Stop every robot, and leave ROS 2 if no other world of this process plays on
        them."""
        if self._link is not None:
            link, self._link = self._link, None
            link.users -= 1
            if link.users <= 0:
                link.close()

    # -- episode -----------------------------------------------------------------------------
    def seed(self, seed: int | None) -> None:
        self.model.seed(seed)

    def reset(self, start: Start | None = None, *, episode: int | None = None) -> Observation:
        """Choose the start as the arena does, place the robots there (the sim's reset), and
        observe."""
        self.model.reset(start, episode=episode)
        start = self.model.poses() if start is None else start
        link = self._connected()
        self._place(link, start)
        if any(self._held):
            raise ReadingError(self.topics.grasp_of(self._held.index(True)), "out-of-range",
                               "a robot holds the box right after a reset")  # fmt: skip
        self._t, self._done, self._outcome = 0, False, None
        return self._joint

    def _place(self, link, start: Start) -> None:
        """The robots to ``start`` (the sim's reset), and observe."""
        t0 = self._now_ns()
        if link.last_stamp < 0:
            self._sense(self._read(link, t0, start))
        else:
            link.drain()
            link.reset(start)
            self._sense(self._read(link, t0))
        self._start, link.owner = start, self

    def observations(self) -> tuple[Observation, ...]:
        return self._obs

    def step(self, actions: Sequence[int]) -> StepResult:
        self._check_step(actions)
        carrying = all(self._held)
        twists = [action_twist(a if carrying or not h else STAND, self.substeps)
                  for a, h in zip(actions, self._held, strict=True)]  # fmt: skip
        link = self._link
        if link.owner is not self:
            # another world of this process moved the robots since (the in-process greedy
            # check between episodes, which the schedule may play after this world's reset):
            # at an episode's start they go back to its start, the same state again
            if self._t:
                raise RuntimeError("another world moved these robots in the middle of an episode")
            self._place(link, self._start)
        link.drain()
        link.command(twists)
        not_before = 0
        if self.clock == "real":
            time.sleep(self.period)
            link.stop()
            not_before = self._now_ns()
        before = self._held
        self._sense(self._read(link, not_before))
        rewards = [GRASP_REWARD if h and not b else 0.0
                   for h, b in zip(self._held, before, strict=True)]  # fmt: skip
        self._t += 1
        last = self._last
        if any(r.bumper for r in last.robots):
            self._outcome = COLLISION
            rewards = [r + self.collision_reward for r in rewards]
        elif all(self._held) and in_goal(last.box[0], last.box[1], self.layout.goal):
            self._outcome = DELIVERED
            rewards = [r + DELIVERY_REWARD for r in rewards]
        terminated = self._outcome is not None
        truncated = not terminated and self._t >= self.max_steps
        if truncated:
            self._outcome = STEP_LIMIT
        self._done = terminated or truncated
        return StepResult(self._joint, tuple(rewards), terminated, truncated, self._obs)

    def _sense(self, readings: StepReadings) -> None:
        self._last = readings
        self._held = [r.grasp for r in readings.robots]
        self._rows, self._dists = rows(readings, self._box_size, self.layout.goal)
        self._joint, self._obs = observations(self._rows, self.observation_mode)

    def potentials(self) -> tuple[float, ...]:
        """Each robot's shaping potential from the distances its d bins (as the arena's)."""
        return tuple(map(arena_potential, self._held, self._dists))

    # -- views (steps, done and outcome: world.base.World's) ---------------------------------
    def poses(self) -> tuple[tuple[float, float, float], ...]:
        """Every robot's (x, y mm, heading degrees) as last read."""
        if self._last is None:
            return ()
        return tuple((r.x, r.y, math.degrees(r.yaw) % 360.0) for r in self._last.robots)

    def frame(self) -> dict[str, Any]:
        """The arena's frame (:meth:`world.arena.Arena.frame`), from the robots' readings."""
        last = self._last
        if last is None:
            return {"robots": [], "grasps": [], "box": [], "carrying": False, "ranges": [],
                    "readings": []}  # fmt: skip
        bx, by, byaw = last.box
        return {
            "robots": [list(p) for p in self.poses()],
            "grasps": [1 if h else 0 for h in self._held],
            "box": [bx, by, math.degrees(byaw) % 360.0],
            "carrying": all(self._held),
            "ranges": [[_frame_range(m) for m in r.ranges] for r in last.robots],
            "readings": [row[:5] for row in self._rows],
        }

    def scene(self) -> dict[str, Any]:
        return self.model.scene()

    def test_starts(self) -> tuple[Start, ...]:
        return self.model.test_starts()

    def is_free(self, start: Start, gap: float = 0.0) -> bool:
        return self.model.is_free(start, gap)

    def evaluation_starts(self) -> dict[str, tuple[Start, ...]]:
        """The arena's held-out sets, without their ``-noisy`` twins: noise is the robots'
        own here."""
        return {k: v for k, v in self.model.evaluation_starts().items()
                if not k.endswith("-noisy")}  # fmt: skip


def _frame_range(mm: float) -> float:
    """A frame's range: mm, -1 for nothing in range (the arena's), 0 for too close."""
    if math.isfinite(mm):
        return mm
    return -1.0 if mm > 0 else 0.0
