"""The learners a spec can name (``[learner] kind``), and the one way to build or load one.

========== ============================ ================== =====================
kind       learner                      config             snapshot format
========== ============================ ================== =====================
wolf-phc   :class:`WoLFPHC` (default)   WoLFPHCConfig      wolfpack.wolf-phc
phc        :class:`PHC`                 PHCConfig          wolfpack.phc
q          :class:`QLearner`            QConfig            wolfpack.q
hysteretic :class:`HystereticQLearner`  HystereticConfig   wolfpack.hysteretic
========== ============================ ================== =====================

A spec's ``[learner]`` table is the kind's config (its keys, and ``kind`` unless it is the
default); :func:`build_learner` makes a fresh learner of a config, :func:`load_learner` reads
any learner's snapshot by its format name.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from learner.base import Learner
from learner.hysteretic import HystereticConfig, HystereticQLearner
from learner.phc import PHC, PHCConfig
from learner.q_learning import QConfig, QLearner
from learner.snapshot import FORMAT as WOLF_PHC_FORMAT
from learner.snapshot import SnapshotError, snapshot_format
from learner.wolf_phc import WoLFPHC, WoLFPHCConfig

LearnerConfig = WoLFPHCConfig | PHCConfig | QConfig | HystereticConfig


@dataclass(frozen=True)
class Kind:
    """One kind of learner: its name in specs, its class, config dataclass and format."""

    name: str
    learner: type
    config: type
    format: str


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind("wolf-phc", WoLFPHC, WoLFPHCConfig, WOLF_PHC_FORMAT),
        Kind("phc", PHC, PHCConfig, PHC.FORMAT),
        Kind("q", QLearner, QConfig, QLearner.FORMAT),
        Kind("hysteretic", HystereticQLearner, HystereticConfig, HystereticQLearner.FORMAT),
    )
}
DEFAULT_KIND = "wolf-phc"
_BY_CONFIG = {k.config: k for k in KINDS.values()}
_BY_FORMAT = {k.format: k for k in KINDS.values()}


def kind(name: object) -> Kind:
    """The kind called ``name``; ValueError naming the known ones otherwise."""
    if not isinstance(name, str) or name not in KINDS:
        raise ValueError(f"learner.kind = {name!r} is not a learner; known: {', '.join(KINDS)}")
    return KINDS[name]


def kind_of(config: LearnerConfig) -> str:
    """The kind whose config ``config`` is."""
    k = _BY_CONFIG.get(type(config))
    if k is None:
        raise TypeError(f"{config!r} is not a learner config; known: {list(_BY_CONFIG)}")
    return k.name


def build_learner(n_actions: int, config: LearnerConfig, seed: int | None = None) -> Learner:
    """A fresh learner of ``config``'s kind over ``n_actions`` actions, seeded with ``seed``."""
    return KINDS[kind_of(config)].learner.from_config(n_actions, config, seed=seed)


def load_learner(data: bytes) -> Learner:
    """The learner of any kind's snapshot bytes, by its format name; SnapshotError if the
    bytes are not a valid snapshot of a known format."""
    name = snapshot_format(data)
    k = _BY_FORMAT.get(name)
    if k is None:  # a format of the container that no kind reads
        raise SnapshotError(f"no learner reads snapshots of format {name!r}")
    return k.learner.from_snapshot(data)


def with_kind(config: LearnerConfig, name: str, **changes: float) -> LearnerConfig:
    """``config`` as a config of kind ``name``: the keys both kinds have keep their values,
    the others take the new kind's defaults, then ``changes`` (ValueError / TypeError as the
    config's own).  For comparing learners on one spec: ``with_kind(spec.learner, "q")``."""
    target = kind(name).config
    names = {f.name for f in fields(target)}
    shared = {k: v for k, v in asdict(config).items() if k in names}
    return target(**{**shared, **changes})
