"""Potential-based reward shaping (world/shaping.py, ours, not the paper's): the arena's
potential, terminal states, the telescoping identity, and how training applies it."""

from __future__ import annotations

import math
import random

import pytest

from deploy.spec import SpecError, load_spec, spec_from_dict
from world.arena import COLLISION, FORWARD, ROBOT_RADIUS, Arena, load_arena
from world.base import DELIVERED, World
from world.episodes import Lockstep
from world.shaping import (
    GAP_SCALE_MM,
    GOAL_SCALE_MM,
    PotentialShaping,
    arena_potential,
    discounted_return,
    shaped_reward,
)

from conftest import ROOT

R = ROBOT_RADIUS


@pytest.mark.parametrize(
    ("holding", "mm", "phi"),
    [(False, 0.0, 1.0), (False, 1500.0, 0.5), (False, GAP_SCALE_MM, 0.0), (False, 9e9, 0.0),
     (True, 0.0, 2.0), (True, 300.0, 1.5), (True, GOAL_SCALE_MM, 1.0), (True, 5000.0, 1.0)],
)  # fmt: skip
def test_arena_potential_values(holding, mm, phi):
    assert arena_potential(holding, mm) == pytest.approx(phi)


def test_a_terminal_state_has_potential_zero():
    # a delivery from Phi = 1.9: the shaped reward is 10 - 1.9, whatever Phi(s') would say
    assert shaped_reward(10.0, 1.9, 2.0, 0.96, 1.0, terminal=True) == pytest.approx(8.1)
    assert shaped_reward(0.0, 0.5, 0.6, 0.96, 1.0, terminal=False) == pytest.approx(0.076)
    assert shaped_reward(0.0, 0.5, 0.6, 0.96, 2.0, terminal=False) == pytest.approx(0.152)
    with pytest.raises(ValueError, match="shaping_scale"):
        PotentialShaping(0.96, 0.0)


def _box_gap(x: float, y: float, box: list, size: tuple[float, float]) -> float:
    """Plane geometry: from a robot's rim at (x, y) to the box [x, y, angle in degrees] of
    ``size`` (width, height) mm, the robot's centre outside it."""
    bx, by, deg = box
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    u, v = (x - bx) * c + (y - by) * s, -(x - bx) * s + (y - by) * c  # in the box's frame
    w, h = size[0] / 2, size[1] / 2
    return math.hypot(max(abs(u) - w, 0.0), max(abs(v) - h, 0.0)) - R


def _goal_gap(box: list, goal: tuple) -> float:
    """Plane geometry: from the box's centre to the goal region [x0, x1, y0, y1]."""
    (x, y, _), (x0, x1, y0, y1) = box, goal
    return math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1))


def _geometric_potentials(env: Arena) -> list[float]:
    """Each robot's Phi from the frame's poses alone: 1 - gap / 3000 before a grasp, 2 -
    goal distance / 600 while holding (world/shaping.py's definition)."""
    f, lay = env.frame(), env.layout
    tx0, tx1, ty0, ty1 = lay.target
    out = []
    for (x, y, _), held in zip(f["robots"], f["grasps"], strict=True):
        if held:
            out.append(2.0 - min(_goal_gap(f["box"], lay.goal), GOAL_SCALE_MM) / GOAL_SCALE_MM)
        else:
            gap = _box_gap(x, y, f["box"], (tx1 - tx0, ty1 - ty0))
            out.append(1.0 - min(gap, GAP_SCALE_MM) / GAP_SCALE_MM)
    return out


def test_the_arena_potential_follows_the_box_then_the_goal():
    """Arena.potentials against plane geometry: robot 1 500 mm below the box, robot 2 300 mm
    left of it, both driving at it: robot 2 grasps (its Phi is then the box's distance to
    the goal), robot 1 grasps too, and the two carry (and turn) the box until it hits a wall."""
    lay = load_arena("paper")
    env = Arena(lay, 2)
    x0, _, y0, y1 = lay.target
    env.reset(((x0 + 70.0, y0 - R - 500.0, 90.0), (x0 - R - 300.0, (y0 + y1) / 2, 0.0)))
    phi = env.potentials()
    assert phi == pytest.approx((1 - 500.0 / GAP_SCALE_MM, 1 - 300.0 / GAP_SCALE_MM), abs=1e-6)
    seen = []
    while not env.done:
        env.step([FORWARD, FORWARD])
        seen.append((tuple(env.frame()["grasps"]), env.potentials()))
        assert env.potentials() == pytest.approx(_geometric_potentials(env), abs=1e-6)
    assert [g for g, _ in seen if g != (0, 0)][:1] == [(0, 1)] and (1, 1) in dict(seen)
    carried = {p for g, p in seen if g == (1, 1)}
    assert len(carried) > 5 and all(min(p) > 1.0 for p in carried)  # the box moved, held
    assert env.outcome == COLLISION


def test_sensor_noise_leaves_the_potentials_alone():
    """Phi is the true state's: a noisy arena's observations differ from a clean one's, its
    potentials are the same, step by step."""
    lay = load_arena("paper")
    clean = Arena(lay, 2, 300, seed=5)
    noisy = Arena(lay, 2, 300, sensor_noise=40.0, bearing_noise=20.0, seed=5)
    rng = random.Random(2)
    differ = 0
    for e in range(3):
        a, b = clean.reset(episode=e), noisy.reset(episode=e)
        assert clean.potentials() == noisy.potentials()
        while not clean.done:
            acts = [rng.choice((0, 0, 1, 2)), rng.choice((0, 0, 1, 2))]
            a, b = clean.step(acts), noisy.step(acts)
            differ += a.observation != b.observation
            assert clean.potentials() == noisy.potentials() and a.rewards == b.rewards
        assert noisy.done and clean.outcome == noisy.outcome
    assert differ > 10


def _random_episode(env, rng, gamma, start=None):
    env.reset(start, episode=0)
    shaping = PotentialShaping(gamma)
    phi = env.potentials()
    first = phi
    rewards, shaped = [], []
    while True:
        res = env.step([rng.randrange(4), rng.randrange(4)])
        nxt = env.potentials()
        shaped.append(shaping.rewards(res.rewards, phi, nxt, res.terminated))
        rewards.append(res.rewards)
        phi = nxt
        if res.terminated or res.truncated:
            return first, phi, rewards, shaped, res.terminated


def test_shaped_discounted_returns_telescope():
    """sum_t g^t r'_t = sum_t g^t r_t + g^T Phi(s_T) - Phi(s_0), with Phi(s_T) = 0 when the
    episode ends in a terminal state (so shaping cannot change which policy is best)."""
    gamma = 0.96
    rng = random.Random(7)
    ends = set()
    for max_steps in (40, 40, 40, 2000, 2000, 2000):
        env = Arena(load_arena("paper"), 2, max_steps, starts="tests")
        first, last, rewards, shaped, terminal = _random_episode(env, rng, gamma)
        ends.add(terminal)
        T = len(rewards)
        for i in range(2):
            lhs = discounted_return([s[i] for s in shaped], gamma)
            end = 0.0 if terminal else gamma**T * last[i]
            rhs = discounted_return([r[i] for r in rewards], gamma) + end - first[i]
            assert lhs == pytest.approx(rhs, abs=1e-9)
    assert ends == {False, True}  # both truncated and terminal episodes were checked


class Recorder(World):
    """A world played as it is, noting every episode's joint actions (by episode number)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.kind, self.n_agents, self.n_actions = world.kind, world.n_agents, world.n_actions
        self.action_names, self.max_steps = world.action_names, world.max_steps
        self.observation_space, self.state_space = world.observation_space, world.state_space
        self.actions: dict[int | None, list[list[int]]] = {}
        self._playing: int | None = None

    def reset(self, start=None, *, episode=None):
        self._playing = episode
        self.actions[episode] = []
        return self.world.reset(start, episode=episode)

    def step(self, actions):
        self.actions[self._playing].append(list(actions))
        return self.world.step(actions)

    def observations(self):
        return self.world.observations()

    def potentials(self):
        return self.world.potentials()

    def frame(self):
        return self.world.frame()

    def scene(self):
        return self.world.scene()

    def evaluation_starts(self):
        return self.world.evaluation_starts()

    @property
    def steps(self) -> int:
        return self.world.steps

    @property
    def done(self) -> bool:
        return self.world.done

    @property
    def outcome(self) -> str | None:
        return self.world.outcome


def replay(world: World, episode: int, actions, shaping: PotentialShaping | None) -> dict:
    """Episode ``episode`` played again in ``world`` with ``actions``, its returns summed
    here from the world's own rewards, step by step: the task's returns, and with
    ``shaping`` the shaped ones (:func:`world.shaping.shaped_reward` of the world's
    potentials) and each step's shaped rewards."""
    world.reset(episode=episode)
    n = world.n_agents
    returns, shaped, shown = [0.0] * n, [0.0] * n, []
    phi = world.potentials()
    for acts in actions:
        res = world.step(acts)
        nxt = world.potentials()
        step = []
        for i in range(n):
            returns[i] += res.rewards[i]
            if shaping is not None:
                step.append(shaped_reward(res.rewards[i], phi[i], nxt[i], shaping.gamma,
                                          shaping.scale, res.terminated))  # fmt: skip
                shaped[i] += step[i]
        shown.append(tuple(step))
        phi = nxt
    assert world.done  # the actions are the whole episode
    return {"steps": world.steps, "returns": returns, "outcome": world.outcome,
            "shaped_returns": shaped if shaping is not None else None, "shown": shown}  # fmt: skip


def assert_records_replay(records, worlds: dict, actions: dict, shaping) -> None:
    """Every episode record (``EpisodeSummary.to_dict`` or a line of episodes.jsonl): its
    steps, outcome, returns and shaped returns are the replay's (:func:`replay`)."""
    for rec in records:
        ep = rec["episode"]
        want = replay(worlds[ep], ep, actions[ep], shaping)
        assert rec["steps"] == want["steps"] and rec["outcome"] == want["outcome"], ep
        assert rec["delivered"] == (want["outcome"] == DELIVERED)
        assert rec["returns"] == want["returns"], ep  # the task's own rewards, unshaped
        if shaping is None:
            assert "shaped_returns" not in rec
        else:
            assert rec["shaped_returns"] == pytest.approx(want["shaped_returns"], abs=1e-9), ep


def _mix_arena() -> Arena:
    return Arena(load_arena("paper"), 2, 60, starts="mix", start_clearance=40.0, seed=3)


@pytest.mark.parametrize("lanes", [1, 3])
def test_training_shows_the_agents_shaped_rewards_and_logs_both_returns(lanes):
    """In 1 lane and in 3 (the replicas' path of Lockstep.advance): the agents are shown
    the shaped rewards, and every episode's summary keeps the world's own returns and the
    shaped ones, each checked against a replay of the episode's actions in a fresh world."""
    shaping = PotentialShaping(0.9, 2.0)
    worlds = [Recorder(_mix_arena()) for _ in range(lanes)]
    loop = Lockstep(worlds, 12, shaping=shaping)
    rng = random.Random(1)
    shown: dict[int, list] = {}  # per episode: the rewards the agents saw, step by step
    summaries = []
    while not loop.finished:
        views = loop.views()
        for r in range(lanes):
            e, step = views[0].episode[r], views[0].step[r]
            if e is not None and step > 0:
                shown.setdefault(e, []).append(tuple(v.reward[r] for v in views))
        nil = loop.expected_nil()
        acts = [[None if nil[r] else rng.choice((0, 0, 0, 1, 2, 3)) for r in range(lanes)]
                for _ in range(2)]  # fmt: skip
        summaries += loop.advance(acts)
    assert sorted(s.episode for s in summaries) == list(range(12))
    actions, played_in = {}, {}
    for r, w in enumerate(worlds):
        for e, acts in w.actions.items():
            actions[e], played_in[e] = acts, r
    assert len(set(played_in.values())) == lanes  # every lane played episodes
    fresh = _mix_arena()
    assert_records_replay([s.to_dict() for s in summaries], dict.fromkeys(actions, fresh),
                          actions, shaping)  # fmt: skip
    for s in summaries:
        assert s.replica == (played_in[s.episode] if lanes > 1 else None)
        want = replay(fresh, s.episode, actions[s.episode], shaping)["shown"]
        assert len(shown[s.episode]) == len(want) == s.steps
        for got, step in zip(shown[s.episode], want, strict=True):
            assert got == pytest.approx(step, abs=1e-12)
    rewarded = [s for s in summaries if any(s.returns)]
    assert rewarded and all(s.returns != s.shaped_returns for s in summaries)  # grasps too


def test_shaping_is_a_spec_option_off_by_default_and_on_in_arena_learn():
    paper = load_spec(ROOT / "deploy" / "specs" / "arena-paper.toml")
    assert paper.shaping() is None and "reward" not in paper.to_dict()
    learn = load_spec(ROOT / "deploy" / "specs" / "arena-learn.toml")
    assert learn.shaping() == PotentialShaping(learn.learner.gamma, 1.0)
    assert (learn.world.observation, learn.world.starts) == ("local", "mix")
    assert (learn.world.tests_share, learn.world.start_clearance) == (0.25, 40.0)
    ln = learn.learner  # Table 4 as written
    assert (ln.epsilon, ln.epsilon_decay, ln.delta_win, ln.delta_lose, ln.alpha, ln.gamma) == (
        0.8, 0.7, 0.25, 0.45, 0.15, 0.96,
    )  # fmt: skip
    assert learn.to_dict()["reward"] == {"shaping": "potential", "shaping_scale": 1.0}
    with pytest.raises(SpecError, match=r"unknown key\(s\) \['shape'\] in \[reward\]"):
        spec_from_dict({"reward": {"shape": "potential"}})
    with pytest.raises(SpecError, match=r"reward\.shaping must be one of"):
        spec_from_dict({"world": {"kind": "arena"}, "reward": {"shaping": "distance"}})
    with pytest.raises(SpecError, match="needs a world with a potential"):
        spec_from_dict({"world": {"kind": "grid"}, "reward": {"shaping": "potential"}})
    with pytest.raises(SpecError, match="shaping_scale must be in"):
        spec_from_dict({"world": {"kind": "arena"}, "reward": {"shaping_scale": -1.0}})
