"""Decentralised learners behind one interface (``learner.base.Learner``): the modified
WoLF-PHC of the paper (eqs. 10-15), PHC, independent Q-learning and hysteretic Q-learning;
``learner.registry`` builds them from a spec's ``[learner]`` table and loads their snapshots."""

from learner.base import Learner
from learner.hysteretic import HystereticConfig, HystereticQLearner
from learner.phc import PHC, PHCConfig
from learner.q_learning import QConfig, QLearner
from learner.registry import (
    DEFAULT_KIND,
    KINDS,
    LearnerConfig,
    build_learner,
    kind_of,
    load_learner,
    with_kind,
)
from learner.snapshot import SnapshotError
from learner.wolf_phc import WoLFPHC, WoLFPHCConfig

__all__ = [
    "DEFAULT_KIND",
    "KINDS",
    "PHC",
    "HystereticConfig",
    "HystereticQLearner",
    "Learner",
    "LearnerConfig",
    "PHCConfig",
    "QConfig",
    "QLearner",
    "SnapshotError",
    "WoLFPHC",
    "WoLFPHCConfig",
    "build_learner",
    "kind_of",
    "load_learner",
    "with_kind",
]
