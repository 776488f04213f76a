"""The evaluation policies beside greedy eq. 26 (agents/choice.py): sampling the learned pi
(eq. 10 with epsilon 0) and epsilon-greedy, chosen by name in ``wolfpack eval`` and the
study; their draws are the evaluation's own, seeded by the run seed and the start, so an
evaluation does not depend on its lanes or on how often it is played."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agents.choice import Choice, choice_generator, parse_choice, sample_pi
from deploy.evaluation import run_evaluation
from deploy.local import train_local
from deploy.spec import load_spec
from storage.rundir import RunDir

SPEC = "deploy/specs/grid-paper-trace.toml"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    spec = load_spec(SPEC).with_overrides(episodes=100, seed=3, name="policies")
    spec = replace(spec, world=replace(spec.world, max_steps=150))
    run_dir = RunDir(tmp_path_factory.mktemp("runs") / "policies")
    train_local(spec, run_dir)
    return spec, run_dir


def _evaluate(spec, run_dir, policy, lanes=None, methods=("qtable",)):
    report = run_evaluation(spec, run_dir, methods=list(methods), policy=policy, lanes=lanes,
                            png=False, log=lambda *a: None)  # fmt: skip
    return [{k: m[k] for k in ("method", "delivered", "steps_by_start", "delivered_by_start")}
            for m in report["methods"]]  # fmt: skip


def test_policy_names():
    assert parse_choice("greedy") == Choice("greedy")
    assert parse_choice("sample") == Choice("sample")
    assert parse_choice("epsilon-greedy") == Choice("epsilon-greedy", 0.05)
    assert parse_choice("epsilon-greedy:0.2").label == "epsilon-greedy:0.2"
    for bad in ("softmax", "sample:0.1", "epsilon-greedy:x", "epsilon-greedy:2"):
        with pytest.raises(ValueError):
            parse_choice(bad)


def test_sampling_pi_draws_by_its_probabilities():
    pi = [0.1, 0.0, 0.6, 0.3]
    rng = np.random.default_rng(0)
    draws = np.bincount([sample_pi(pi, rng.random()) for _ in range(20000)], minlength=4) / 2e4
    assert draws == pytest.approx(pi, abs=0.015)
    assert sample_pi(pi, 0.999999999) == 3


def test_the_generators_are_the_run_seeds_and_the_starts_and_never_alike():
    draws = {
        (seed, agent, start): choice_generator(seed, agent, start).random()
        for seed in (0, 1, 140002) for agent in (0, 1) for start in (0, 1, 55)
    }  # fmt: skip
    assert len(set(draws.values())) == len(draws)  # no two of them share a stream
    assert choice_generator(7, 1, 3).random() == choice_generator(7, 1, 3).random()


def test_sampled_and_epsilon_greedy_evaluations_do_not_depend_on_lanes_or_repeats(trained):
    spec, run_dir = trained
    greedy = _evaluate(spec, run_dir, "greedy")
    for policy in ("sample", "epsilon-greedy:0.3"):
        many = _evaluate(spec, run_dir, policy)
        assert many == _evaluate(spec, run_dir, policy, lanes=1)
        assert many == _evaluate(spec, run_dir, policy, lanes=7)
        assert many != greedy
    assert _evaluate(spec, run_dir, "epsilon-greedy:0") == greedy
    written = {p.name for p in run_dir.path.glob("eval-*.json")}
    assert {"eval-bottom-row.json", "eval-bottom-row-sample.json",
            "eval-bottom-row-epsilon-greedy-0.3.json"} <= written  # fmt: skip


def test_a_sampled_evaluation_follows_the_run_seed(trained):
    spec, run_dir = trained
    other = replace(spec, run=replace(spec.run, seed=spec.run.seed + 1))
    assert _evaluate(spec, run_dir, "sample") != _evaluate(other, run_dir, "sample")


def test_with_an_approximator_sampling_keeps_its_answers_where_the_table_knows_nothing(trained):
    spec, run_dir = trained
    a = _evaluate(spec, run_dir, "sample", methods=("qtable", "kernel"))
    assert a == _evaluate(spec, run_dir, "sample", lanes=3, methods=("qtable", "kernel"))
    assert a[0] != a[1]  # the kernel's answers changed what the tables alone did
