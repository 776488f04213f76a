"""Potential-based reward shaping (world/shaping.py, ours, not the paper's): the arena's
potential, terminal states, the telescoping identity, and how training applies it."""

from __future__ import annotations

import random

import pytest

from deploy.spec import SpecError, load_spec, spec_from_dict
from world.arena import ROBOT_RADIUS, Arena, load_arena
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


def test_the_arena_potential_follows_the_box_then_the_goal():
    lay = load_arena("paper")
    env = Arena(lay, 2)
    x0, _, y0, _ = lay.target
    # robot 1 500 mm below the box (rim to box), robot 2 far away
    env.reset(((x0 + 100.0, y0 - R - 500.0, 90.0), (1500.0, 300.0, 90.0)))
    phi = env.potentials()
    assert phi[0] == pytest.approx(1 - 500.0 / GAP_SCALE_MM, abs=1e-6)
    assert 0.0 < phi[1] < phi[0]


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


def test_training_shows_the_agents_shaped_rewards_and_logs_both_returns():
    shaping = PotentialShaping(0.9, 2.0)
    env = Arena(load_arena("paper"), 2, 60, starts="mix", start_clearance=40.0, seed=3)
    twin = Arena(load_arena("paper"), 2, 60, starts="mix", start_clearance=40.0, seed=3)
    loop = Lockstep(env, 4, shaping=shaping)
    rng = random.Random(1)
    summaries, seen = [], []
    phi = None
    while not loop.finished:
        views = loop.views()
        if views[0].step[0] == 0 and not views[0].terminated[0]:
            twin.reset(episode=views[0].episode[0])
            phi, got = twin.potentials(), [0.0, 0.0]
        nil = loop.expected_nil()[0]
        acts = [None, None] if nil else [rng.randrange(4), rng.randrange(4)]
        if not nil:
            res = twin.step(acts)
            nxt = twin.potentials()
        ended = loop.advance([[a] for a in acts])
        if not nil:
            want = shaping.rewards(res.rewards, phi, nxt, res.terminated)
            assert loop.rewards == want
            got = [g + w for g, w in zip(got, want, strict=True)]
            seen.append(res.rewards)
            phi = nxt
        for s in ended:
            assert s.shaped_returns == pytest.approx(tuple(got))
            summaries.append(s)
    assert len(summaries) == 4
    for s in summaries:
        d = s.to_dict()
        assert set(d) >= {"returns", "shaped_returns"} and d["returns"] != d["shaped_returns"]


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
