"""world/lanes.py: what both schedules show their agents at every tick, one lane or many, and
how it travels (the obs of a tick is its views, field by field)."""

from __future__ import annotations

import random

from bus.ticks import Obs
from world.base import STEP_LIMIT
from world.config import WorldConfig
from world.episodes import Lockstep
from world.evaluation import EvaluationLoop
from world.lanes import LaneViews, nil_lanes


def _check_tick(loop, views: list[LaneViews]) -> None:
    """The views against the lanes' worlds, the nil lanes against the views, and the obs."""
    nil = loop.expected_nil()
    assert len(views) == loop.n_agents and len(nil) == loop.lanes
    for i, v in enumerate(views):
        assert v.tick == loop.tick and v.method == loop.method
        assert nil == nil_lanes(v.episode, v.terminated, v.truncated)
        for r, env in enumerate(loop.envs):
            if v.episode[r] is None:  # idle: nothing shown, nothing ended, answered nil
                assert (v.step[r], v.observation[r], v.reward[r]) == (0, (), 0.0)
                assert nil[r] and not (v.terminated[r] or v.truncated[r])
            else:
                assert v.step[r] == env.steps
                assert v.observation[r] == env.observations()[i]
                outcome = env.outcome  # None while the episode runs
                assert v.truncated[r] == (outcome == STEP_LIMIT)
                assert v.terminated[r] == (outcome not in (None, STEP_LIMIT))
        names = LaneViews._fields
        packed = Obs.pack(**{f: getattr(v, f) for f in names})
        assert packed == Obs(**v._asdict()).encode()
        decoded = Obs.decode(packed)
        assert tuple(getattr(decoded, f) for f in names) == tuple(v)


def _play(loop, rng: random.Random) -> tuple[list, int]:
    """Play ``loop`` to its end with random actions; (what ended, lane-ticks idle)."""
    ended, idle = [], 0
    while not loop.finished:
        views = loop.views()
        _check_tick(loop, views)
        nil = loop.expected_nil()
        idle += views[0].episode.count(None)
        actions = [[None if n else rng.randrange(5) for n in nil] for _ in views]
        ended += loop.advance(actions)
    return ended, idle


def test_training_lanes_show_what_their_worlds_hold_at_every_tick():
    """One lane and three (with a drain every 4 episodes, so lanes go idle and come back):
    the views, the nil lanes the tick driver checks the answers against, the obs."""
    for lanes, drain in ((1, 0), (3, 4)):
        envs = WorldConfig(max_steps=25, replicas=lanes).build_replicas(7)
        loop = Lockstep(envs, 11, drain_every=drain)
        ended, idle = _play(loop, random.Random(lanes))
        assert sorted(s.episode for s in ended) == list(range(11))
        assert (idle > 0) == (lanes > 1)  # lanes wait for the block's last episode
        assert {s.replica for s in ended} == ({None} if lanes == 1 else {0, 1, 2})


def test_evaluation_lanes_show_what_their_worlds_hold_at_every_tick():
    """Four lanes over six starts and two passes: lanes go idle when their pass has no start
    left and begin the next pass together."""
    config = WorldConfig(max_steps=25)
    envs = [config.build(3) for _ in range(4)]
    starts = list(envs[0].evaluation_starts()["bottom-row"][:6])
    loop = EvaluationLoop(envs, starts, ["qtable", "kernel"])
    ended, idle = _play(loop, random.Random(0))
    assert len(ended) == 12 and loop.finished and idle > 0
    for method in ("qtable", "kernel"):
        assert [e.start for e in loop.episodes(method)] == list(range(6))
