"""The approximators' pure core: Nadaraya-Watson against statsmodels and a dense reference,
training data from real snapshots, the action modes, the MLP, model files."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.evaluate import greedy_rollout
from agents.robot import Robot
from approximator import actions
from approximator.base import ModelError
from approximator.cache import AnswerCache
from approximator.data import TrainingData, from_snapshots, informed
from approximator.kernel import CV_FACTORS, NadarayaWatson, nearest_distance, paper_bandwidth
from approximator.mlp import MLPApproximator
from approximator.models import KernelApproximator, build_model, load_model
from deploy.evaluation import evaluate
from deploy.local import train_local
from deploy.spec import load_spec
from learner.wolf_phc import WoLFPHC
from storage.rundir import RunDir
from world.grid import GridTransport, bottom_row_starts
from world.spaces import MultiDiscrete

from conftest import ROOT, run_wolfpack

SPACE = MultiDiscrete((1, 1, 0, 1, 1, 0), (8, 7, 2, 8, 7, 2))


def dense_reference(X, Y, Xq, sigma):
    """Eq. 18 in one shot: one matrix product plus exp, no chunking, no shift."""
    d2 = (Xq**2).sum(1)[:, None] + (X**2).sum(1)[None, :] - 2 * Xq @ X.T
    w = np.exp(-np.maximum(d2, 0) / (2 * sigma**2))
    return (w @ Y) / w.sum(1, keepdims=True)


@pytest.fixture(scope="module")
def trained():
    spec = load_spec(ROOT / "deploy" / "specs" / "grid-paper-trace.toml")
    run = train_local(spec.with_overrides(seed=1, episodes=40, name="t"))
    env = spec.world.build(spec.world_seed())
    snaps = {r.agent_id: r.snapshot() for r in run.robots}
    return run.robots, env, from_snapshots(snaps, env.observation_space)


# -- Nadaraya-Watson --------------------------------------------------------------------------
@pytest.mark.parametrize("d,sigma", [(1, 0.3), (3, 0.7), (6, 1.5)])
def test_kernel_matches_statsmodels_kernelreg(d, sigma):
    from statsmodels.nonparametric.kernel_regression import KernelReg

    rng = np.random.default_rng(d)
    X = rng.normal(size=(150, d))
    y = np.sin(X[:, 0]) + 0.5 * X[:, -1] ** 2 + rng.normal(scale=0.1, size=150)
    Xq = rng.normal(size=(40, d)) * 1.5
    ours = NadarayaWatson(sigma).fit(X, y[:, None]).predict(Xq)[:, 0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        oracle = KernelReg(y, X, var_type="c" * d, reg_type="lc", bw=[sigma] * d).fit(Xq)[0]
    np.testing.assert_allclose(ours, oracle, rtol=1e-9, atol=1e-12)


def test_kernel_matches_the_dense_reference_whatever_the_chunk():
    rng = np.random.default_rng(0)
    X, Y, Xq = rng.normal(size=(500, 4)), rng.normal(size=(500, 3)), rng.normal(size=(333, 4))
    ref = dense_reference(X, Y, Xq, 0.8)
    for chunk in (8, 8 * 500 * 7, 1 << 30):  # one row, seven rows, everything at once
        got = NadarayaWatson(0.8, chunk_bytes=chunk).fit(X, Y).predict(Xq)
        np.testing.assert_allclose(got, ref, rtol=1e-10)


def test_far_queries_are_finite_and_take_the_nearest_samples():
    X = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
    Y = np.array([[1.0], [2.0], [7.0]])
    nw = NadarayaWatson(0.1).fit(X, Y)
    far = np.array([[1e4, 1e4], [-1e4, 0.0]])
    with np.errstate(invalid="ignore"):
        assert not np.isfinite(dense_reference(X, Y, far, 0.1)).any()  # the naive maths: 0/0
    pred, dist = nw.predict_with_distance(far)
    assert np.all(np.isfinite(pred))
    assert pred[0, 0] == pytest.approx(7.0) and pred[1, 0] == pytest.approx(1.0)
    assert dist[0] == pytest.approx(math.hypot(1e4 - 5, 1e4 - 5))


def test_bandwidth_rules():
    X = np.linspace(0, 20, 201)[:, None]  # nearest-neighbour distance 0.1
    Y = np.sin(X) + np.random.default_rng(0).normal(scale=0.3, size=X.shape)
    assert NadarayaWatson("paper").fit(X, Y).bandwidth_ == pytest.approx(
        201 / (20 * math.sqrt(2 * math.log(2)))
    )
    assert paper_bandwidth(1000) == pytest.approx(42.466, abs=1e-3)
    assert NadarayaWatson(0.3).fit(X, Y).bandwidth_ == 0.3
    cv = NadarayaWatson("cv").fit(X, Y)
    assert min(abs(cv.bandwidth_ - f * 0.1) for f in CV_FACTORS) < 1e-9
    # the choice minimises the leave-one-out error, and beats both ends of the grid
    scores = cv.cv_scores_
    best = scores[cv.bandwidth_]
    assert best == min(scores.values())
    assert best < scores[min(scores)] and best < scores[max(scores)]
    assert NadarayaWatson("cv").fit(X, Y).bandwidth_ == cv.bandwidth_


def test_priestley_chao_on_an_even_design():
    x = np.linspace(0, 10, 2001)[:, None]
    pc = NadarayaWatson(0.2, estimator="pc").fit(x, np.sin(x))
    q = np.array([[3.0], [5.0], [7.0]])
    # a Gaussian of width sigma smooths sin by exp(-sigma^2 / 2) (interior points)
    np.testing.assert_allclose(pc.predict(q)[:, 0], np.sin(q[:, 0]) * math.exp(-0.02), atol=2e-3)


@pytest.mark.parametrize(
    "args,err",
    [
        (("wide",), "bandwidth"),
        ((-1.0,), "positive"),
        ((float("nan"),), "positive"),
        ((1.0, "epanechnikov"), "kernel"),
        ((1.0, "gaussian", "ll"), "estimator"),
    ],
)
def test_bad_options_are_errors(args, err):
    with pytest.raises(ValueError, match=err):
        NadarayaWatson(*args)


def test_bad_data_is_an_error():
    nw = NadarayaWatson(1.0)
    with pytest.raises(ValueError, match="rows"):
        nw.fit(np.zeros((3, 2)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="NaN"):
        nw.fit(np.array([[0.0, np.nan]]), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="zero samples"):
        nw.fit(np.zeros((0, 2)), np.zeros((0, 1)))
    nw.fit(np.zeros((3, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="features"):
        nw.predict(np.zeros((1, 3)))


@given(
    arrays(np.float64, (12, 2), elements=st.floats(-50, 50)),
    arrays(np.float64, (12, 2), elements=st.floats(-1e3, 1e3)),
    arrays(np.float64, (5, 2), elements=st.floats(-1e6, 1e6)),
    st.floats(0.01, 100),
)
def test_estimates_are_convex_combinations(X, Y, Xq, sigma):
    pred = NadarayaWatson(sigma).fit(X, Y).predict(Xq)
    assert np.all(np.isfinite(pred))
    tol = 1e-9 * (1 + np.abs(Y).max())
    assert np.all(pred >= Y.min(0) - tol) and np.all(pred <= Y.max(0) + tol)
    perm = np.random.default_rng(0).permutation(12)
    np.testing.assert_allclose(
        NadarayaWatson(sigma).fit(X[perm], Y[perm]).predict(Xq), pred, rtol=1e-9, atol=tol
    )


def test_nearest_distance():
    X = np.array([[0.0, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(nearest_distance(X, [[0.0, 0.0], [3.0, 5.0], [6, 8]]), [0, 1, 5])


# -- training data ----------------------------------------------------------------------------
def test_training_data_from_real_snapshots(trained):
    robots, env, data = trained
    space = env.observation_space
    n = robots[0].learner.n_states
    assert data.n_samples == n and data.visited.all()  # both agents see the same joint states
    assert data.agents == (0, 1) and data.n_actions == 5
    assert [space.index(o) for o in data.observations] == sorted(robots[0].learner.states())
    for row in range(0, n, max(1, n // 50)):
        s = space.index(data.observations[row])
        for col, r in enumerate(robots):
            assert data.actions[row, col] == r.learner.greedy_action(s)  # eq. 26, same ties
            np.testing.assert_array_equal(data.q[row, col], r.learner.q_values(s))


def test_training_data_masks_states_an_agent_never_visited():
    space = MultiDiscrete((0,), (9,))
    a, b = WoLFPHC(3, **_cfg()), WoLFPHC(3, **_cfg())
    a.update(1, 2, 1.0, 2, True)
    b.update(2, 0, 1.0, 3, True)
    b.update(5, 1, 1.0, 3, True)
    data = from_snapshots({0: a.to_snapshot(), 1: b.to_snapshot()}, space)
    assert data.observations[:, 0].tolist() == [1, 2, 5]
    assert data.visited.tolist() == [[True, False], [False, True], [False, True]]
    assert data.actions.tolist() == [[2, -1], [-1, 0], [-1, 1]]
    assert np.isnan(data.q[0, 1]).all() and data.q[0, 0, 2] > 0
    model = KernelApproximator("vote", 0.1)
    assert model.fit(data, space).accuracy == 1.0
    assert len(model._groups) == 2  # each agent regresses on its own states only
    acts, dist = model.act([[1], [5], [9]])
    assert acts.tolist() == [[2, 0], [2, 1], [2, 1]] and dist.tolist() == [0, 0, 4]


def _cfg():
    return {"alpha": 0.5, "gamma": 0.9, "delta_win": 0.1, "delta_lose": 0.2, "epsilon": 0.0}


def test_informed_samples_drop_flat_q_rows(trained):
    _, _, data = trained
    inf = informed(data)
    flat = np.all(data.q == data.q[:, :, :1], axis=2)
    assert flat.any() and (~flat).any()
    assert inf.visited.tolist() == (data.visited & ~flat).tolist()
    assert (inf.actions[~inf.visited] == -1).all()


def test_bad_snapshots_are_errors():
    with pytest.raises(ValueError):
        from_snapshots({0: b"not a snapshot"}, SPACE)
    with pytest.raises(ValueError, match="no snapshots"):
        from_snapshots({}, SPACE)
    learner = WoLFPHC(5, **_cfg())
    learner.update(SPACE.size + 5, 0, 1.0, 0, True)  # a state index outside the space
    with pytest.raises(ValueError, match="outside"):
        from_snapshots({0: learner.to_snapshot()}, SPACE)


# -- action modes -----------------------------------------------------------------------------
def test_action_modes_decode():
    paper = np.array([[0.2, 5.7], [2.49, 3.51]])  # 1-based indices, rounded and clipped
    assert actions.decode(paper, "paper", 2, 5).tolist() == [[0, 4], [1, 3]]
    vote = np.array([[0.1, 0.6, 0.3, 0, 0, 0, 0, 0, 0, 1.0]])
    assert actions.decode(vote, "vote", 2, 5).tolist() == [[1, 4]]
    with pytest.raises(ValueError, match="mode"):
        actions.decode(paper, "mean", 2, 5)


@pytest.mark.parametrize("mode", ["vote", "q"])
def test_a_narrow_kernel_reproduces_the_training_actions(trained, mode):
    _, env, data = trained
    data = informed(data) if mode == "q" else data
    model = KernelApproximator(mode, 0.05)
    report = model.fit(data, env.observation_space)
    assert report.accuracy == 1.0 and report.samples == data.n_samples


def test_kernel_options_and_per_agent_weights(trained):
    _, env, data = trained
    space = env.observation_space
    model = KernelApproximator("q", 1.0, other_weight=0.3, element_weights=[1, 1, 3])
    model.fit(data, space)
    assert len(model._groups) == 2  # per agent: each weighs its own block fully
    w0 = model._groups[0][1].tolist()
    assert w0 == pytest.approx([1, 1, 3, 0.3, 0.3, 0.9])
    for bad in (
        {"mode": "mean"},
        {"bandwidth": "wide"},
        {"other_weight": 0.0},
        {"samples": "some"},
        {"features": "pca"},
    ):
        with pytest.raises(ModelError):
            KernelApproximator(**bad)
    with pytest.raises(ModelError, match="element_weights"):
        KernelApproximator(element_weights=[1, 1]).fit(data, space)


# -- the MLP ----------------------------------------------------------------------------------
def test_paper_networks_have_the_paper_shapes(trained):
    _, env, data = trained
    m = MLPApproximator("paper", epochs=1)
    m.fit(data, env.observation_space)
    widths = [p.shape for p in m.net.parameters()][::2]
    assert widths == [(50, 6), (20, 50), (10, 20), (2, 10)]  # Table 2
    m._n_agents = 2
    arena = m._make_net(16)
    assert [layer.out_features for layer in arena if hasattr(layer, "out_features")] == [
        40,
        25,
        15,
        10,
        2,
    ]  # fmt: skip  (Table 5)
    assert m.summary()["learning_rate"] == 0.08 and MLPApproximator("paper").options["epochs"] == 23


def test_our_mlp_learns_a_rule_and_stops_early():
    space = MultiDiscrete((1, 1), (8, 7))
    obs = np.array([(x, y) for x in range(1, 9) for y in range(1, 8)])
    acts = np.stack([(obs[:, 0] > 4).astype(int), np.where(obs[:, 1] > 3, 3, 2)], axis=1)
    data = TrainingData(obs, acts, np.zeros((56, 2, 5)), np.ones((56, 2), bool), (0, 1), 5)
    m = MLPApproximator("ours", epochs=150, holdout=0.0, batch_size=16)
    report = m.fit(data, space)
    assert report.accuracy == 1.0 and report.extra["epochs"] == 150
    # with a held-out share, training stops once validation stops improving
    early = MLPApproximator("ours", epochs=5000, holdout=0.3, patience=5, batch_size=16)
    assert early.fit(data, space).extra["epochs"] < 5000


_FIT_SCRIPT = """
import hashlib, sys
sys.path.insert(0, {root!r})
from deploy.local import train_local
from deploy.spec import load_spec
from approximator.data import from_snapshots
from approximator.mlp import MLPApproximator
spec = load_spec({spec!r}).with_overrides(seed=1, episodes=15, name="t")
run = train_local(spec)
env = spec.world.build(spec.world_seed())
data = from_snapshots({{r.agent_id: r.snapshot() for r in run.robots}}, env.observation_space)
for mode in ("ours", "paper"):
    m = MLPApproximator(mode, epochs=4, seed=3)
    m.fit(data, env.observation_space)
    print(hashlib.sha256(b"".join(w.tobytes() for w in m.weights().values())).hexdigest())
"""


def _digest(m) -> str:
    return hashlib.sha256(b"".join(w.tobytes() for w in m.weights().values())).hexdigest()


def test_mlp_fits_are_deterministic_bit_for_bit_across_processes():
    spec = ROOT / "deploy" / "specs" / "grid-paper-trace.toml"
    script = _FIT_SCRIPT.format(root=str(ROOT), spec=str(spec))
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
        env={"OMP_NUM_THREADS": "2", "PATH": "/usr/bin:/bin"},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    theirs = out.stdout.split()
    # and in this process too, whatever torch's thread setting here
    run = train_local(load_spec(spec).with_overrides(seed=1, episodes=15, name="t"))
    env = load_spec(spec).world.build(0)
    data = from_snapshots({r.agent_id: r.snapshot() for r in run.robots}, env.observation_space)
    ours = []
    for mode in ("ours", "paper"):
        m = MLPApproximator(mode, epochs=4, seed=3)
        m.fit(data, env.observation_space)
        ours.append(_digest(m))
    assert ours == theirs and len(set(ours)) == 2
    other = MLPApproximator("ours", epochs=4, seed=4)
    other.fit(data, env.observation_space)
    assert _digest(other) != ours[0]


# -- model files ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "method,options",
    [
        ("kernel", {"mode": "paper", "bandwidth": "paper"}),
        ("kernel", {"mode": "vote", "bandwidth": "cv"}),
        ("kernel", {"mode": "q", "bandwidth": 0.7, "other_weight": 0.5}),
        ("mlp", {"mode": "ours", "epochs": 5}),
        ("mlp", {"mode": "paper", "epochs": 1}),
    ],
)
def test_models_round_trip_through_bytes(trained, method, options):
    _, env, data = trained
    model = build_model(method, options)
    model.fit(data, env.observation_space)
    again = load_model(model.to_bytes())
    queries = np.array([SPACE.unindex(i) for i in range(0, SPACE.size, 97)])
    a1, d1 = model.act(queries)
    a2, d2 = again.act(queries)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(d1, d2)
    assert a1.shape == (len(queries), 2) and a1.min() >= 0 and a1.max() <= 4
    assert again.summary() == model.summary()


def test_bad_model_bytes_and_methods_are_errors():
    for junk in (b"", b"\x93\x01", b"\x81\xa6format\xa3bad"):
        with pytest.raises(ModelError):
            load_model(junk)
    with pytest.raises(ModelError, match="method"):
        build_model("svm")
    with pytest.raises(ModelError, match="options"):
        build_model("kernel", {"colour": "red"})
    with pytest.raises(ModelError, match="epochs"):
        build_model("mlp", {"epochs": 0})


# -- the robot asks its fallback ---------------------------------------------------------------
def test_robot_asks_the_fallback_only_where_its_table_knows_nothing():
    space = MultiDiscrete((0,), (9,))
    learner = WoLFPHC(3, **_cfg())
    learner.update(1, 2, 1.0, 2, True)  # state 1 learned: Q = [0, 0, 0.5]
    learner.update(3, 1, 0.0, 4, True)  # state 3 visited, Q still flat
    asked = []

    def fallback(obs):
        asked.append(tuple(obs))
        return 0

    r = Robot(0, learner, space, fallback=fallback)
    assert [r.greedy_action([s]) for s in (1, 3, 5)] == [2, learner.greedy_action(3), 0]
    assert asked == [(5,)]
    r2 = Robot(0, learner, space, fallback=fallback, ask="uninformed")
    asked.clear()
    assert [r2.greedy_action([s]) for s in (1, 3, 5)] == [2, 0, 0]
    assert asked == [(3,), (5,)]
    with pytest.raises(ValueError, match="ask"):
        Robot(0, learner, space, ask="always")


# -- evaluation -------------------------------------------------------------------------------
def test_loop_escape_changes_only_paths_that_repeat_a_state(trained):
    robots, env, _ = trained
    short = GridTransport(env.layout, 2, max_steps=60)
    starts = bottom_row_starts(env.layout, 2)
    plain = evaluate(short, {r.agent_id: r.snapshot() for r in robots}, "qtable", starts)
    esc = evaluate(short, {r.agent_id: r.snapshot() for r in robots}, "qtable", starts, escape=True)
    assert esc.delivered >= plain.delivered and esc.delivered > 0
    for p, e in zip(plain.paths, esc.paths, strict=True):
        if len(set(p)) == len(p):  # no state seen twice: the escape never acts
            assert e == p
    assert len(starts) == 56 and len(set(starts)) == 56


def test_wolfpack_eval_on_a_local_run(tmp_path):
    r = run_wolfpack(
        "train", "--local", "--spec", "grid-paper-trace", "--episodes", "30", "--seed", "4",
        "--run", "ev", "--runs-dir", str(tmp_path), "--no-progress", cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    report: dict = {"methods": []}
    for method in ("qtable", "kernel"):  # (mlp takes the same path: a fitted model answers)
        r = run_wolfpack(
            "eval", "--run", "ev", "--runs-dir", str(tmp_path), "--method", method, cwd=tmp_path
        )
        assert r.returncode == 0, r.stderr
        assert method in r.stdout and "delivered" in r.stdout
        one = json.loads((tmp_path / "ev" / "eval-bottom-row.json").read_text())["methods"]
        report["methods"] += one
    assert [m["method"] for m in report["methods"]] == ["qtable", "kernel"]
    assert all(m["starts"] == 56 for m in report["methods"])
    assert report["methods"][0]["approximator_share"] == 0.0
    assert report["methods"][1]["approximator_share"] > 0
    assert (tmp_path / "ev" / "eval-bottom-row.png").stat().st_size > 10_000
    # the table's own answer is the learner's greedy rollout, start by start
    spec = load_spec(tmp_path / "ev" / "spec.toml")
    env = spec.world.build(spec.world_seed())
    rd = RunDir(tmp_path / "ev")
    robots = [
        Robot(i, WoLFPHC.from_snapshot(rd.read_snapshot(i)), env.observation_space) for i in (0, 1)
    ]
    delivered = sum(
        greedy_rollout(env, robots, s).delivered for s in bottom_row_starts(env.layout, 2)
    )
    assert report["methods"][0]["delivered"] == delivered
    r = run_wolfpack("eval", "--run", "nothing-here", "--runs-dir", str(tmp_path), cwd=tmp_path)
    assert r.returncode == 2 and "spec" in r.stderr


# -- the service's answer cache ---------------------------------------------------------------
def test_answer_cache_holds_one_model_version_per_method_and_is_bounded():
    states = [(1, 2), (3, 4), (5, 6), (7, 8)]
    entries = [((i, 4 - i), float(i)) for i in range(4)]
    cache = AnswerCache(max_states=3)
    assert cache.lookup("kernel", 1, states[:2]) == [None, None]
    cache.store("kernel", 1, states[:2], entries[:2])
    assert cache.lookup("kernel", 1, states[:3]) == [entries[0], entries[1], None]
    assert cache.lookup("kernel", 2, states[:1]) == [None]  # another version's answers
    assert cache.lookup("mlp", 1, states[:1]) == [None]  # another method's
    cache.store("kernel", 1, states[2:], entries[2:])  # 4 states, at most 3: the oldest goes
    assert cache.size("kernel") == 3
    assert cache.lookup("kernel", 1, states) == [None, *entries[1:]]
    cache.store("mlp", 1, states[:1], [((0, 0), 0.0)])  # methods are apart
    assert cache.size("kernel") == 3 and cache.size("mlp") == 1
    # a new fit of the kernel (version 2): the version 1 answers are dropped, not mixed in
    cache.store("kernel", 2, states[:1], [((4, 4), 0.5)])
    assert cache.size("kernel") == 1
    assert cache.lookup("kernel", 2, states[:2]) == [((4, 4), 0.5), None]
    assert cache.lookup("kernel", 1, states[1:2]) == [None]
    cache.clear()
    assert cache.size("kernel") == cache.size("mlp") == 0
    off = AnswerCache(max_states=0)  # keeps nothing: every query computed
    off.store("kernel", 1, states[:1], entries[:1])
    assert off.lookup("kernel", 1, states[:1]) == [None] and off.size("kernel") == 0
    with pytest.raises(ValueError, match="max_states"):
        AnswerCache(-1)


def test_a_state_has_the_same_actions_alone_and_in_any_batch(trained):
    """What the service's per-state cache leans on: a state's actions do not depend on the
    other states of the batch it was computed in (the raw outputs may differ in the last
    bits between batch sizes, BLAS' sums are ordered differently; the actions do not), for
    both default models on every state of the grid's observation space."""
    _, env, data = trained
    sp = env.observation_space
    grid = np.stack(np.meshgrid(*[np.arange(lo, hi + 1) for lo, hi in zip(sp.low, sp.high,
                                                                           strict=True)],
                                indexing="ij"), -1).reshape(-1, len(sp.low))  # fmt: skip
    rng = np.random.default_rng(0)
    states = grid[rng.permutation(len(grid))]
    for method in ("kernel", "mlp"):
        model = build_model(method)
        model.fit(data, sp)
        whole = model.act(states)[0]
        for size in (1, 3, 64, 1000):
            picked = states[: 3000 if size == 1 else len(states)]
            parts = np.concatenate(
                [model.act(picked[i : i + size])[0] for i in range(0, len(picked), size)]
            )
            assert (parts == whole[: len(picked)]).all(), (method, size)


def test_the_act_reply_packer_gives_the_bytes_of_encode():
    from approximator.service import RequestError, act_result_bytes
    from bus.approximation import ActResult

    rows, dist = ((1, 2), (3, 4)), (0.0, 1.5)
    assert act_result_bytes("kernel", 2, (0, 1), rows, dist) == (
        ActResult("kernel", 2, (0, 1), rows, dist).encode()
    )
    assert act_result_bytes("mlp", 2, (0, 1), rows, dist, 1) == (
        ActResult("mlp", 2, (1,), ((2,), (4,)), dist).encode()
    )
    with pytest.raises(RequestError) as exc:
        act_result_bytes("kernel", 2, (0, 1), rows, dist, 5)
    assert exc.value.reason == "unknown-agent" and "agent 5" in str(exc.value)
