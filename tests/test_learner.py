"""WoLF-PHC (eqs. 10-15): worked updates, invariants under any reward sequence, snapshots."""

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from learner import SnapshotError, WoLFPHC, WoLFPHCConfig

TABLE1 = dict(alpha=0.1, gamma=0.98, delta_win=0.1, delta_lose=0.35, epsilon=0.7)


def make(n_actions=5, seed=1, **kw):
    return WoLFPHC(n_actions, seed=seed, **{**TABLE1, **kw})


def test_initial_values_eq10():
    L = make()
    assert L.q_values(123).tolist() == [0.0] * 5
    assert L.policy(123).tolist() == [0.2] * 5
    assert L.visits(123) == 0 and L.n_states == 0


def test_one_update_by_hand():
    L = make()
    L.update(0, 2, 1.0, 1, False)
    # eq. 11: Q = 0.9 * 0 + 0.1 * (1 + 0.98 * 0)
    assert L.q_values(0)[2] == pytest.approx(0.1)
    assert L.visits(0) == 1
    # eq. 12 with C = 1: pi_bar becomes pi (uniform)
    assert L.average_policy(0) == pytest.approx([0.2] * 5)
    # eq. 15: sum pi Q = 0.02 == sum pi_bar Q, not winning -> delta_lose = 0.35
    # eqs. 13-14: every other action loses min(0.2, 0.35 / 4) = 0.0875
    assert L.policy(0) == pytest.approx([0.1125, 0.1125, 0.55, 0.1125, 0.1125])


def test_winning_uses_delta_win():
    L = make()
    L.update(0, 2, 1.0, 1, False)
    L.update(0, 2, 1.0, 1, False)
    # now sum pi Q (pi moved toward action 2) > sum pi_bar Q: winning, step 0.1 / 4
    pi = L.policy(0)
    assert pi[0] == pytest.approx(0.1125 - 0.025)
    assert pi[2] == pytest.approx(0.55 + 4 * 0.025)


def test_bootstrap_and_terminal_updates():
    L = make(alpha=0.5, gamma=0.9)
    L.update(1, 0, 10.0, 99, True)
    assert L.q_values(1)[0] == pytest.approx(5.0)
    L.update(0, 3, 0.0, 1, False)
    assert L.q_values(0)[3] == pytest.approx(0.5 * 0.9 * 5.0)


def test_policy_update_happens_at_terminal_steps_too():
    L = make()
    L.update(7, 1, 10.0, 8, True)
    assert L.visits(7) == 1 and L.policy(7)[1] > 0.2


def test_delta_lose_below_delta_win_is_rejected():
    with pytest.raises(ValueError, match=r"delta_lose .* must be >= delta_win"):
        make(delta_win=0.3, delta_lose=0.1)
    make(delta_win=0.2, delta_lose=0.2)  # plain PHC is fine


@pytest.mark.parametrize(
    "bad", [dict(alpha=0.0), dict(gamma=1.0), dict(epsilon=1.5), dict(delta_win=0.0)]
)
def test_out_of_range_hyper_parameters(bad):
    with pytest.raises(ValueError):
        make(**bad)


def test_epsilon_decays_per_episode():
    L = make(epsilon_decay=0.5, epsilon_min=0.1)
    L.end_episode()
    assert L.epsilon == pytest.approx(0.35)
    for _ in range(10):
        L.end_episode()
    assert L.epsilon == pytest.approx(0.1)
    assert L.episodes == 11


def test_act_explores_and_exploits():
    L = make(epsilon=0.0)
    for _ in range(30):
        L.update(0, 4, 1.0, 0, True)
    assert L.policy(0)[4] == pytest.approx(1.0)
    assert {L.act(0) for _ in range(200)} == {4}
    L.epsilon = 1.0
    assert len({L.act(0) for _ in range(500)}) == 5


def test_greedy_action_eq26_ties_and_unvisited():
    L = make()
    assert L.greedy_action(5) == 0 and not L.has_state(5)
    L.update(5, 3, 1.0, 6, True)
    assert L.greedy_action(5) == 3


def test_tuple_states_are_supported():
    L = make()
    s = (0, 2, 1, 8, 8, 0, 0, 1)
    L.update(s, 1, 1.0, (1, 1), False)
    assert L.q_values(s)[1] == pytest.approx(0.1)
    assert WoLFPHC.from_snapshot(L.to_snapshot()).q_values(s)[1] == pytest.approx(0.1)


def test_eligibility_trace_propagates_reward_backwards():
    plain, traced = make(epsilon=0.0), make(epsilon=0.0, trace_lambda=0.9)
    for L in (plain, traced):
        L.update(0, 1, 0.0, 1, False)
        L.update(1, 1, 0.0, 2, False)
        L.update(2, 1, 10.0, 3, True)
    assert plain.q_values(0)[1] == 0.0
    # the trace of (0, right) after two steps is (gamma * lambda)^2
    assert traced.q_values(0)[1] == pytest.approx(0.1 * (0.98 * 0.9) ** 2 * 10.0)
    assert traced.q_values(2)[1] == pytest.approx(plain.q_values(2)[1])


# -- invariants (property tests) -------------------------------------------------------------
transitions = st.lists(
    st.tuples(
        st.integers(0, 6),  # state
        st.integers(0, 4),  # action
        st.floats(-100, 100, allow_nan=False),  # reward
        st.integers(0, 6),  # next state
        st.booleans(),  # done
    ),
    min_size=1,
    max_size=200,
)


@settings(max_examples=150, deadline=None)
@given(
    transitions,
    st.floats(0.01, 1.0),
    st.floats(0.0, 1.0),
    st.floats(0.0, 0.95),
)
def test_pi_and_pi_bar_stay_on_the_simplex(seq, dw, extra, lam):
    dl = min(1.0, dw + extra)
    L = WoLFPHC(
        5, alpha=0.3, gamma=0.9, delta_win=dw, delta_lose=dl, epsilon=0.5, seed=3, trace_lambda=lam
    )
    for s, a, r, s2, d in seq:
        L.update(s, a, r, s2, d)
        for p in (L.policy(s), L.average_policy(s)):
            assert np.all(p >= 0.0)
            assert math.isclose(p.sum(), 1.0, abs_tol=1e-9)
        assert L.act(s) in range(5)


def reference_q_learning(seq, alpha, gamma, n_actions):
    Q = {}
    for s, a, r, s2, d in seq:
        q = Q.setdefault(s, [0.0] * n_actions)
        v = 0.0 if d else max(Q.get(s2, [0.0] * n_actions))
        q[a] = (1 - alpha) * q[a] + alpha * (r + gamma * v)
    return Q


@settings(max_examples=150, deadline=None)
@given(transitions)
def test_delta_one_is_q_learning(seq):
    """Section 3.1: "when delta = 1, PHC is equivalent to Q-learning": the Q-table is the one
    plain Q-learning computes, and (two actions, so delta / (|A| - 1) = 1) the policy is the
    greedy one after every update: epsilon-greedy Q-learning exactly."""
    seq = [(s, a % 2, r, s2, d) for s, a, r, s2, d in seq]
    L = WoLFPHC(2, alpha=0.2, gamma=0.9, delta_win=1.0, delta_lose=1.0, epsilon=0.0, seed=0)
    for s, a, r, s2, d in seq:
        L.update(s, a, r, s2, d)
        q, pi = L.q_values(s), L.policy(s)
        assert sorted(pi.tolist()) == [0.0, 1.0]
        assert q[int(np.argmax(pi))] == q.max()
    ref = reference_q_learning(seq, 0.2, 0.9, 2)
    for s, q in ref.items():
        assert L.q_values(s).tolist() == q


# -- snapshots -------------------------------------------------------------------------------
def trained(seed=0, n=500, **kw):
    L = make(seed=seed, **kw)
    rng = random.Random(seed)
    for _ in range(n):
        s = rng.randrange(40)
        L.update(s, L.act(s), rng.choice([0.0, 0.0, 1.0]), rng.randrange(40), rng.random() < 0.05)
        if rng.random() < 0.02:
            L.end_episode()
    return L


def test_snapshot_round_trip_is_exact():
    L = trained(trace_lambda=0.5, epsilon_decay=0.9)
    data = L.to_snapshot()
    M = WoLFPHC.from_snapshot(data)
    assert M.to_snapshot() == data
    assert list(M.states()) == list(L.states())
    for k, v in L.tables().items():
        assert np.array_equal(v, M.tables()[k])
    assert M.epsilon == L.epsilon and M.episodes == L.episodes
    # the generator state travels too: both continue identically
    assert [L.act(3) for _ in range(50)] == [M.act(3) for _ in range(50)]


def test_snapshots_are_deterministic():
    assert trained(seed=4).to_snapshot() == trained(seed=4).to_snapshot()
    assert trained(seed=4).to_snapshot() != trained(seed=5).to_snapshot()


def test_corrupt_and_foreign_snapshots_are_clear_errors():
    import msgpack

    data = bytearray(trained().to_snapshot())
    with pytest.raises(SnapshotError, match="not msgpack"):
        WoLFPHC.from_snapshot(bytes(data[: len(data) // 2]))
    flipped = bytearray(data)
    flipped[-10] ^= 0xFF
    with pytest.raises(SnapshotError, match="CRC"):
        WoLFPHC.from_snapshot(bytes(flipped))
    with pytest.raises(SnapshotError, match="not a wolfpack"):
        WoLFPHC.from_snapshot(msgpack.packb({"format": "other", "version": 1}))
    with pytest.raises(SnapshotError, match="not a wolfpack"):
        WoLFPHC.from_snapshot(msgpack.packb([1, 2, 3]))
    outer = msgpack.unpackb(bytes(data))
    outer["version"] = 99
    with pytest.raises(SnapshotError, match="version 99"):
        WoLFPHC.from_snapshot(msgpack.packb(outer))
    with pytest.raises(SnapshotError):
        WoLFPHC.from_snapshot(b"")


def test_config_dataclass_builds_a_learner():
    cfg = WoLFPHCConfig()
    L = WoLFPHC.from_config(5, cfg, seed=1)
    assert L.config == cfg and L.epsilon == 0.7
