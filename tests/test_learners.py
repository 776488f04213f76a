"""Every learner behind one interface (learner.base.Learner, learner.registry): the update
rules by hand, snapshots, the spec's [learner] kind, and the behaviour each learner's paper
reports on a small matrix game.

A stateless game is a one-state learner: state 0, every step an episode that terminated
(``done``, no bootstrap; ``end_episode`` after it), the same classes the grid uses.
"""

from __future__ import annotations

import random
import re
from collections import Counter
from dataclasses import asdict, fields

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from approximator.data import from_snapshots
from deploy.spec import SpecError, load_spec, spec_from_dict
from learner import (
    DEFAULT_KIND,
    KINDS,
    PHC,
    HystereticQLearner,
    Learner,
    QLearner,
    SnapshotError,
    WoLFPHC,
    build_learner,
    kind_of,
    load_learner,
    with_kind,
)
from learner.snapshot import TABLES
from viewer.qtable import QTable
from world.spaces import MultiDiscrete

from conftest import PAPER, ROOT

NAMES = list(KINDS)


def trained(name: str, seed: int = 0, n: int = 400, rewards=(0.0, 0.0, 1.0, -1.0), **changes):
    """A learner of kind ``name`` after ``n`` random transitions over 30 states."""
    config = with_kind(KINDS[DEFAULT_KIND].config(), name, epsilon_decay=0.9, **changes)
    learner = build_learner(5, config, seed=seed)
    rng = random.Random(seed)
    for _ in range(n):
        s = rng.randrange(30)
        r = rng.choice(rewards)
        learner.update(s, learner.act(s), r, rng.randrange(30), rng.random() < 0.05)
        if rng.random() < 0.03:
            learner.end_episode()
    learner.end_episode()
    return learner


# -- the interface and the registry ----------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_every_kind_is_a_learner_with_its_own_format(name):
    k = KINDS[name]
    learner = build_learner(4, k.config(), seed=0)
    assert isinstance(learner, k.learner) and isinstance(learner, Learner)
    assert kind_of(learner.config) == name and k.format == f"wolfpack.{name}"
    assert learner.n_actions == 4 and learner.episodes == 0 and learner.prior is None
    assert learner.epsilon == k.config().epsilon
    # an unvisited state: Q = 0, a uniform policy, no row, action 0 in eq. 26
    assert learner.q_values(9).tolist() == [0.0] * 4
    assert learner.policy(9) == pytest.approx([0.25] * 4)
    assert not learner.has_state(9) and learner.visits(9) == 0 and learner.n_states == 0
    assert learner.greedy_action(9) == 0
    learner.update(9, 2, 1.0, 10, False)
    assert learner.has_state(9) and learner.visits(9) == 1 and list(learner.states()) == [9]
    assert set(learner.tables()) == {*TABLES[k.format], "visits"}


def test_the_registry_and_the_snapshot_container_agree():
    assert NAMES == ["wolf-phc", "phc", "q", "hysteretic"] and DEFAULT_KIND == "wolf-phc"
    assert sorted(k.format for k in KINDS.values()) == sorted(TABLES)
    assert TABLES["wolfpack.wolf-phc"] == ("q", "pi", "pi_bar")  # the bytes of old snapshots


@pytest.mark.parametrize("name", NAMES)
def test_snapshots_round_trip_exactly_and_load_by_format(name):
    learner = trained(name, trace_lambda=0.5)
    data = learner.to_snapshot()
    again = load_learner(data)
    assert type(again) is type(learner) and again.to_snapshot() == data
    assert KINDS[name].learner.from_snapshot(data).to_snapshot() == data
    assert list(again.states()) == list(learner.states())
    for key, table in learner.tables().items():
        assert np.array_equal(table, again.tables()[key])
    assert (again.epsilon, again.episodes, again.config) == (
        learner.epsilon,
        learner.episodes,
        learner.config,
    )
    # the generator travels too: both go on identically
    for s in range(30):
        assert learner.act(s) == again.act(s)
        learner.update(s, 1, 1.0, s + 1, False)
        again.update(s, 1, 1.0, s + 1, False)
    assert learner.to_snapshot() == again.to_snapshot()
    assert trained(name, seed=3).to_snapshot() == trained(name, seed=3).to_snapshot()
    assert trained(name, seed=3).to_snapshot() != trained(name, seed=4).to_snapshot()


def test_a_snapshot_of_one_kind_is_refused_by_another_with_its_format():
    q = trained("q").to_snapshot()
    with pytest.raises(SnapshotError, match=r"a wolfpack\.q snapshot, not wolfpack\.wolf-phc"):
        WoLFPHC.from_snapshot(q)
    with pytest.raises(SnapshotError, match=r"not wolfpack\.phc"):
        PHC.from_snapshot(q)
    with pytest.raises(SnapshotError, match=r"format 'other'; known: wolfpack.wolf-phc"):
        load_learner(msgpack.packb({"format": "other", "version": 1}))
    with pytest.raises(SnapshotError, match="not msgpack"):
        load_learner(q[: len(q) // 2])
    # a Q-learner's snapshot has no policy table: a body that claims one is short a field
    outer = msgpack.unpackb(trained("phc").to_snapshot())
    outer["format"] = "wolfpack.wolf-phc"
    with pytest.raises(SnapshotError, match="'pi_bar' is missing"):
        load_learner(msgpack.packb(outer))


def test_snapshots_are_taken_between_a_replicas_episodes():
    learner = build_learner(5, KINDS["q"].config(trace_lambda=0.5), seed=0)
    learner.update(0, 1, 0.0, 1, False, slot=2)
    with pytest.raises(ValueError, match="in progress"):
        learner.to_snapshot()
    learner.end_episode(2)
    assert load_learner(learner.to_snapshot()).visits(0) == 1


def test_with_kind_keeps_the_shared_keys():
    wolf = KINDS["wolf-phc"].config(alpha=0.2, gamma=0.9, delta_win=0.05, trace_lambda=0.7)
    q = with_kind(wolf, "q")
    assert asdict(q) == dict(alpha=0.2, gamma=0.9, epsilon=0.7, epsilon_decay=0.5,
                             epsilon_min=0.0, trace_lambda=0.7)  # fmt: skip
    assert with_kind(wolf, "phc", delta=0.3).delta == 0.3
    assert with_kind(wolf, "hysteretic").beta == 0.01
    with pytest.raises(ValueError, match=r"beta must be in \[0, alpha\)"):
        with_kind(wolf, "hysteretic", beta=0.5)
    with pytest.raises(ValueError, match=r"learner\.kind = 'sarsa' is not a learner"):
        with_kind(wolf, "sarsa")


# -- the update rules by hand ----------------------------------------------------------------
def test_q_learning_by_hand():
    q = QLearner(5, seed=0, alpha=0.5, gamma=0.9, epsilon=0.0)
    q.update(1, 0, 10.0, 99, True)  # terminal: Q = 0.5 * 0 + 0.5 * 10
    assert q.q_values(1)[0] == pytest.approx(5.0)
    q.update(0, 3, 0.0, 1, False)  # bootstrap from max Q(1, .) = 5
    assert q.q_values(0)[3] == pytest.approx(0.5 * 0.9 * 5.0)
    q.update(0, 3, -2.0, 1, False)  # a negative TD error moves at alpha too
    assert q.q_values(0)[3] == pytest.approx(2.25 + 0.5 * (-2.0 + 4.5 - 2.25))
    assert q.visits(0) == 2 and q.n_states == 2


def test_hysteretic_moves_up_at_alpha_and_down_at_beta():
    h = HystereticQLearner(3, seed=0, alpha=0.5, beta=0.1, gamma=0.9, epsilon=0.0)
    h.update(0, 1, 10.0, 0, True)  # delta = +10: alpha
    assert h.q_values(0)[1] == pytest.approx(5.0)
    h.update(0, 1, -10.0, 0, True)  # delta = -15: beta
    assert h.q_values(0)[1] == pytest.approx(5.0 - 0.1 * 15.0)
    h.update(0, 2, -4.0, 0, False)  # delta = -4 + 0.9 * 3.5 - 0 < 0: beta
    assert h.q_values(0)[2] == pytest.approx(0.1 * (-4.0 + 0.9 * 3.5))
    with pytest.raises(ValueError, match="beta = alpha is plain Q-learning"):
        HystereticQLearner(3, alpha=0.1, beta=0.1)


def test_phc_is_wolf_phc_without_win_or_lose():
    """PHC with step delta moves exactly as WoLF-PHC with delta_win = delta_lose = delta
    (the same draws, Q and pi to the bit), traces included."""
    kw = dict(alpha=0.2, gamma=0.9, epsilon=0.3, epsilon_decay=0.95, trace_lambda=0.6)
    phc = PHC(5, seed=7, delta=0.2, **kw)
    wolf = WoLFPHC(5, seed=7, delta_win=0.2, delta_lose=0.2, **kw)
    rng = random.Random(1)
    for _ in range(600):
        s, s2 = rng.randrange(20), rng.randrange(20)
        a = phc.act(s)
        assert wolf.act(s) == a
        r, done = rng.choice([0.0, 1.0, -0.5]), rng.random() < 0.1
        phc.update(s, a, r, s2, done)
        wolf.update(s, a, r, s2, done)
        if done:
            phc.end_episode()
            wolf.end_episode()
    mine, theirs = phc.tables(), wolf.tables()
    for key in ("q", "pi", "visits"):
        assert np.array_equal(mine[key], theirs[key]), key
    assert [phc.greedy_action(s) for s in range(20)] == [wolf.greedy_action(s) for s in range(20)]


def test_phc_policy_climbs_delta_towards_the_greedy_action():
    p = PHC(5, seed=0, alpha=0.1, gamma=0.98, delta=0.1, epsilon=0.0)
    p.update(0, 2, 1.0, 1, False)
    assert p.policy(0) == pytest.approx([0.2 - 0.025] * 2 + [0.3] + [0.2 - 0.025] * 2)
    for _ in range(40):
        p.update(0, 2, 1.0, 1, False)
    assert p.policy(0) == pytest.approx([0, 0, 1, 0, 0]) and {p.act(0) for _ in range(50)} == {2}


def test_q_policy_is_the_epsilon_greedy_distribution_it_acts_from():
    q = QLearner(4, seed=0, alpha=0.5, gamma=0.9, epsilon=0.2)
    q.update(0, 1, 1.0, 0, True)
    q.update(0, 3, 1.0, 0, True)  # actions 1 and 3 tie for the largest Q
    assert q.policy(0) == pytest.approx([0.05, 0.45, 0.05, 0.45])
    counts = Counter(q.act(0) for _ in range(20_000))
    freq = np.array([counts[a] for a in range(4)]) / 20_000
    assert np.abs(freq - q.policy(0)).max() < 0.015  # ties broken at random, by its generator
    assert q.greedy_action(0) == 1  # eq. 26: ties to the lowest index
    q.epsilon = 0.0
    assert {q.act(0) for _ in range(200)} == {1, 3}


@pytest.mark.parametrize("name", ["q", "hysteretic"])
def test_q_traces_propagate_reward_backwards(name):
    """Naive Q(lambda), replacing traces, as WoLF-PHC's: (0, right) after two steps has the
    trace (gamma lambda)^2; with hysteresis a negative TD error reaches it at beta."""
    config = with_kind(KINDS[DEFAULT_KIND].config(), name, epsilon=0.0, trace_lambda=0.9)
    learner = build_learner(5, config, seed=0)
    for s, r in ((0, 0.0), (1, 0.0), (2, 10.0)):
        learner.update(s, 1, r, s + 1, s == 2)
    assert learner.q_values(0)[1] == pytest.approx(0.1 * (0.98 * 0.9) ** 2 * 10.0)
    assert learner.q_values(2)[1] == pytest.approx(1.0)
    for s, r in ((0, 0.0), (1, 0.0), (2, -10.0)):
        learner.update(s, 1, r, s + 1, s == 2)
    rate = 0.1 if name == "q" else 0.01
    assert learner.q_values(2)[1] == pytest.approx(1.0 + rate * (-10.0 - 1.0), rel=1e-6)


transitions = st.lists(
    st.tuples(
        st.integers(0, 6),
        st.integers(0, 4),
        st.floats(-100, 100, allow_nan=False),
        st.integers(0, 6),
        st.booleans(),
    ),
    min_size=1,
    max_size=150,
)


@settings(max_examples=100, deadline=None)
@given(transitions, st.floats(0.0, 0.09))
def test_the_q_learners_are_the_textbook_rule(seq, beta):
    """Q-learning's table is the one a plain dictionary implementation computes; the
    hysteretic one takes beta exactly where the TD error is negative."""
    ref_q: dict[int, list[float]] = {}
    ref_h: dict[int, list[float]] = {}
    q = QLearner(5, seed=0, alpha=0.1, gamma=0.9)
    h = HystereticQLearner(5, seed=0, alpha=0.1, beta=beta, gamma=0.9)
    for s, a, r, s2, d in seq:
        for ref, rate_down in ((ref_q, 0.1), (ref_h, beta)):
            row = ref.setdefault(s, [0.0] * 5)
            target = r if d else r + 0.9 * max(ref.get(s2, [0.0] * 5))
            rate = 0.1 if target - row[a] >= 0 else rate_down
            row[a] = (1 - rate) * row[a] + rate * target
        q.update(s, a, r, s2, d)
        h.update(s, a, r, s2, d)
    for learner, ref in ((q, ref_q), (h, ref_h)):
        for s, row in ref.items():
            assert learner.q_values(s).tolist() == row


@settings(max_examples=60, deadline=None)
@given(transitions, st.floats(0.01, 1.0), st.floats(0.0, 0.95))
def test_phc_policy_stays_on_the_simplex(seq, delta, lam):
    p = PHC(5, seed=3, alpha=0.3, gamma=0.9, delta=delta, epsilon=0.5, trace_lambda=lam)
    for s, a, r, s2, d in seq:
        p.update(s, a, r, s2, d)
        pi = p.policy(s)
        assert np.all(pi >= 0.0) and pi.sum() == pytest.approx(1.0, abs=1e-9)
        assert p.act(s) in range(5)


@pytest.mark.parametrize("name", NAMES)
def test_snapshot_readers_break_ties_as_the_learner_does(name):
    """The approximator's training data and the viewer's table read any kind's snapshot and
    give eq. 26's action with the learner's tie-break (many rows of a random learner tie)."""
    learner = trained(name, n=80, rewards=(0.0,) * 9 + (1.0,))
    space = MultiDiscrete(low=(0,), high=(29,))
    data = from_snapshots({0: learner.to_snapshot()}, space)
    table = QTable(learner.to_snapshot())
    ties = 0
    for row, (s,) in enumerate(data.observations.tolist()):
        q = learner.q_values(s)
        ties += int((q == q.max()).sum() > 1)
        assert data.actions[row, 0] == learner.greedy_action(s) == table.greedy_action(s)
        np.testing.assert_array_equal(data.q[row, 0], q)
    assert ties > 0


def test_a_prior_gives_new_rows_their_first_q_values():
    for name in NAMES:
        learner = build_learner(3, KINDS[name].config(), seed=0)
        learner.prior = lambda s: [float(s), 0.5, 0.0]
        learner.update(4, 2, 0.0, 5, True)
        assert learner.q_values(4)[:2].tolist() == [4.0, 0.5], name


# -- the spec's [learner] table --------------------------------------------------------------
def spec_text(learner_table: str) -> str:
    text = PAPER.read_text()
    start = text.index("[learner]")
    end = text.index("\n[", start + 1)
    return text[:start] + learner_table + text[end:]


def test_a_learner_table_without_kind_is_wolf_phc_and_keeps_its_digest(tmp_path):
    plain = load_spec(PAPER)
    assert kind_of(plain.learner) == "wolf-phc" and "kind" not in plain.to_dict()["learner"]
    p = tmp_path / "explicit.toml"
    p.write_text(PAPER.read_text().replace("[learner]\n", '[learner]\nkind = "wolf-phc"\n'))
    assert load_spec(p).digest() == plain.digest()
    # the built-in specs' digests as they were before [learner] kind existed (main 383f627)
    before = {"grid-paper": "01aa2dc3b9e6b67d", "grid-paper-trace": "5b723b71307d4c5c",
              "arena-paper": "a461b22e6abc115b", "arena-learn": "ae03bcdfd9491611"}  # fmt: skip
    for name, digest in before.items():
        assert load_spec(ROOT / "deploy" / "specs" / f"{name}.toml").digest() == digest, name


@pytest.mark.parametrize("name", ["phc", "q", "hysteretic"])
def test_a_spec_names_its_learner_and_round_trips(tmp_path, name):
    config = with_kind(load_spec(PAPER).learner, name)
    table = "\n".join(
        [
            "[learner]",
            f'kind = "{name}"',
            *(f"{f.name} = {int(v) if v == int(v) else v}" for f, v in _items(config)),
        ]
    )
    p = tmp_path / f"{name}.toml"
    p.write_text(spec_text(table + "\n"))
    spec = load_spec(p)
    assert spec.learner == config and kind_of(spec.learner) == name
    assert all(isinstance(v, float) for v in asdict(spec.learner).values())  # 1 read as 1.0
    assert spec.to_dict()["learner"]["kind"] == name
    assert spec.digest() != load_spec(PAPER).digest()
    again = tmp_path / "again.toml"
    again.write_text(spec.to_toml())
    assert load_spec(again) == spec and load_spec(again).digest() == spec.digest()
    assert spec_from_dict(spec.to_dict()).digest() == spec.digest()  # world/info's round trip


def _items(config):
    return [(f, getattr(config, f.name)) for f in fields(config)]


BAD_TABLES = {
    'kind = "q"\ndelta_win = 0.1': "unknown key(s) ['delta_win'] in [learner] of kind 'q'",
    'kind = "phc"\ndelta_lose = 0.3': "in [learner] of kind 'phc'; known: ['kind', 'alpha'",
    "beta = 0.01": "unknown key(s) ['beta'] in [learner]; known: ['kind', 'alpha'",
    'kind = "sarsa"': "learner.kind = 'sarsa' is not a learner; known: wolf-phc, phc, q,",
    "kind = 3": "learner.kind = 3 is not a learner",
    'kind = "hysteretic"\nalpha = 0.1\nbeta = 0.2': "beta must be in [0, alpha)",
    'kind = "q"\nalpha = "fast"': "learner.alpha = 'fast' should be float",
    'kind = "phc"\ndelta = 0.0': "delta must be in (0, 1]",
}


@pytest.mark.parametrize(("table", "message"), BAD_TABLES.items())
def test_a_bad_learner_table_names_the_key(tmp_path, table, message):
    p = tmp_path / "bad.toml"
    p.write_text(spec_text(f"[learner]\n{table}\n"))
    with pytest.raises(SpecError, match=re.escape(message)) as exc:
        load_spec(p)
    assert str(p) in str(exc.value)


# -- the matrix games ------------------------------------------------------------------------
# Matching pennies (Bowling and Veloso 2002; zero-sum): the row player wins 1
# when the coins match, the column player when they differ; the one equilibrium is mixed,
# (1/2, 1/2) for both.
MATCHING_PENNIES = [[1, -1], [-1, 1]]
# Rock-paper-scissors (Bowling and Veloso 2002; zero-sum): equilibrium 1/3 each.
ROCK_PAPER_SCISSORS = [[0, -1, 1], [1, 0, -1], [-1, 1, 0]]
# The climbing game (Claus and Boutilier 1998; both agents get the same reward):
# (a, a) = 11 is optimal, but -30 next to it drives independent learners to (c, c) or (b, b).
CLIMBING = [[11, -30, 0], [-30, 7, 6], [0, 0, 5]]
# The penalty game (Claus and Boutilier 1998, with k = -100; shared reward): two optimal
# joint actions (a, a) and (c, c) = 10, miscoordination costs k, (b, b) = 2 is safe.
PENALTY = [[10, 0, -100], [0, 2, 0], [-100, 0, 10]]


def play(game, row: Learner, col: Learner, steps: int, zero_sum: bool, watch_from: int = -1):
    """Repeated play of a stateless game (state 0, every step an episode); returns the
    largest distance of either player's policy from the uniform mixed strategy over the
    steps from ``watch_from`` on (every tenth step; -1: not watched, 0.0)."""
    n = len(game)
    far = 0.0
    for t in range(steps):
        a, b = row.act(0), col.act(0)
        r = game[a][b]
        row.update(0, a, r, 0, True)
        col.update(0, b, -r if zero_sum else r, 0, True)
        row.end_episode()
        col.end_episode()
        if 0 <= watch_from <= t and t % 10 == 0:
            far = max(far, np.abs(row.policy(0) - 1 / n).max(), np.abs(col.policy(0) - 1 / n).max())
    return far


# Small constant steps for both (delta_lose = 4 delta_win for WoLF, PHC's delta = delta_win),
# alpha 0.3 (Q follows the opponent quickly), 5 % exploration, 20,000 plays; "settled" is
# within 0.1 of the equilibrium over the whole last fifth of play.
ZERO_SUM = dict(alpha=0.3, gamma=0.0, epsilon=0.05, epsilon_decay=1.0)
STEPS, SEEDS = 20_000, range(8)


@pytest.mark.parametrize("game", [MATCHING_PENNIES, ROCK_PAPER_SCISSORS], ids=["mp", "rps"])
def test_wolf_phc_converges_to_the_mixed_equilibrium_where_phc_keeps_cycling(game):
    """Bowling and Veloso 2002 (their matching pennies and rock-paper-scissors figures):
    PHC's policies circle the equilibrium without converging, WoLF-PHC's spiral into it."""
    n = len(game)
    wolf, phc = [], []
    for seed in SEEDS:
        a, b = 2 * seed, 2 * seed + 1  # the two players' seeds
        w = [WoLFPHC(n, seed=s, delta_win=5e-4, delta_lose=2e-3, **ZERO_SUM) for s in (a, b)]
        p = [PHC(n, seed=s, delta=5e-4, **ZERO_SUM) for s in (a, b)]
        wolf.append(play(game, *w, STEPS, zero_sum=True, watch_from=STEPS * 4 // 5))
        phc.append(play(game, *p, STEPS, zero_sum=True, watch_from=STEPS * 4 // 5))
    settled_wolf = sum(f < 0.1 for f in wolf)
    cycling_phc = sum(f > 0.2 for f in phc)
    assert settled_wolf >= 7, f"WoLF-PHC settled on {settled_wolf}/8 seeds: {wolf}"
    assert cycling_phc >= 7, f"PHC still cycling on {cycling_phc}/8 seeds: {phc}"


# Both learners of a kind: alpha 0.1 (Matignon et al.'s), beta 0.01 for the hysteretic ones,
# epsilon-greedy from 1.0 decayed by 0.999 a play, 3,000 plays; then the greedy joint action.
COOPERATIVE = dict(alpha=0.1, gamma=0.0, epsilon=1.0, epsilon_decay=0.999)


def greedy_joint_actions(game, make, seeds=range(20), steps=3_000) -> Counter:
    out: Counter = Counter()
    for seed in seeds:
        row, col = make(2 * seed), make(2 * seed + 1)
        play(game, row, col, steps, zero_sum=False)
        out[(row.greedy_action(0), col.greedy_action(0))] += 1
    return out


def test_hysteretic_learners_find_the_climbing_games_optimum_where_q_learners_do_not():
    """Matignon, Laurent and Le Fort-Piat 2007 (climbing game): hysteretic learners reach
    the optimal joint action; independent Q-learners mostly settle on a suboptimal
    equilibrium ((c, c) = 5 or (b, b) = 7)."""
    hysteretic = greedy_joint_actions(
        CLIMBING, lambda s: HystereticQLearner(3, seed=s, beta=0.01, **COOPERATIVE)
    )
    plain = greedy_joint_actions(CLIMBING, lambda s: QLearner(3, seed=s, **COOPERATIVE))
    assert hysteretic[(0, 0)] >= 18, hysteretic
    assert plain[(0, 0)] <= 2, plain
    assert plain[(2, 2)] + plain[(1, 1)] >= 18, plain


def test_hysteretic_learners_coordinate_in_the_penalty_game_where_q_learners_play_safe():
    """Matignon et al. 2007 (penalty game, k = -100): hysteretic learners agree on one of
    the two optimal joint actions; independent Q-learners mostly retreat to (b, b) = 2."""
    hysteretic = greedy_joint_actions(
        PENALTY, lambda s: HystereticQLearner(3, seed=s, beta=0.01, **COOPERATIVE)
    )
    plain = greedy_joint_actions(PENALTY, lambda s: QLearner(3, seed=s, **COOPERATIVE))
    assert hysteretic[(0, 0)] + hysteretic[(2, 2)] >= 18, hysteretic
    assert plain[(0, 0)] + plain[(2, 2)] <= 2, plain
