"""Run specs: one TOML file says everything a run is a function of (with its seed).

::

    [run]          name, seed, episodes
    [world]        kind, layout, agents, max_steps, obstacles, layout_seed   (world.config)
    [learner]      kind (wolf-phc, the default; phc; q; hysteretic) and its config's keys;
                   wolf-phc: alpha, gamma, delta_win, delta_lose, epsilon, epsilon_decay,
                   epsilon_min, trace_lambda                              (learner.registry)
    [reward]       shaping, shaping_scale   (training rewards only; ours, world.shaping)
    [snapshots]    every        (publish / write each agent's snapshot every K episodes)
    [evaluation]   every        (in-process runs: greedy check of the joint policy every N)
    [approximator] method, timeout, ask   (how robots use the approximator in evaluation)
    [supervision]  restarts, backoff   (``wolfpack up`` restarts a crashed process at most
                   ``restarts`` times, waiting ``backoff`` seconds, doubled each time)

Unknown tables or keys are errors, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import hashlib
import json
import logging
import tomllib
import zlib
from dataclasses import asdict, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path

import numpy as np

from bus.keys import check_run
from learner.registry import DEFAULT_KIND, LearnerConfig, kind, kind_of
from learner.wolf_phc import WoLFPHCConfig
from world.config import RANDOM_OBSTACLES, WorldConfig
from world.shaping import SHAPINGS, PotentialShaping

log = logging.getLogger("wolfpack.spec")


class SpecError(ValueError):
    """A spec file that cannot be used, with the reason."""


@dataclass(frozen=True)
class RunConfig:
    name: str = "run"
    seed: int = 0
    episodes: int = 100

    def __post_init__(self) -> None:
        check_run_name(self.name)
        if self.episodes < 1:
            raise ValueError(f"run.episodes must be >= 1, got {self.episodes}")
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"run.seed must be in [0, 2^63), got {self.seed}")


@dataclass(frozen=True)
class SnapshotConfig:
    every: int = 10

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError(f"snapshots.every must be >= 1, got {self.every}")


@dataclass(frozen=True)
class EvaluationConfig:
    every: int = 1

    def __post_init__(self) -> None:
        if self.every < 0:
            raise ValueError(f"evaluation.every must be >= 0 (0 = never), got {self.every}")


@dataclass(frozen=True)
class ApproximatorConfig:
    """How robots use the approximator service when they act greedily: which ``method``
    answers, how long (seconds) a robot waits for ``approximator/act`` before it falls back
    to its own table, and when it asks (``unvisited`` states, or ``uninformed`` ones too:
    visited with a still-constant Q row, see ``agents.robot.Robot.knows``)."""

    method: str = "kernel"
    timeout: float = 0.1
    ask: str = "unvisited"

    def __post_init__(self) -> None:
        if self.method not in ("kernel", "mlp"):
            raise ValueError(f"approximator.method must be kernel or mlp, got {self.method!r}")
        if not 0 < self.timeout <= 60:
            raise ValueError(f"approximator.timeout must be in (0, 60] s, got {self.timeout}")
        if self.ask not in ("unvisited", "uninformed"):
            raise ValueError(f"approximator.ask must be unvisited or uninformed, got {self.ask!r}")


@dataclass(frozen=True)
class RewardConfig:
    """What the learners are rewarded with in training (ours, not the paper's: the paper
    has the world's rewards only).  ``shaping = "potential"``: potential-based shaping
    (:mod:`world.shaping`), ``r + shaping_scale * (gamma * Phi(s') - Phi(s))`` with the
    learners' gamma, which leaves the optimal policy unchanged; ``"none"`` (the default):
    the world's rewards as they are.  Episode records keep the unshaped returns and, with
    shaping, the shaped ones apart; evaluations are always on the unshaped task."""

    shaping: str = "none"
    shaping_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.shaping not in SHAPINGS:
            raise ValueError(f"reward.shaping must be one of {SHAPINGS}, got {self.shaping!r}")
        if not 0 < self.shaping_scale <= 1000:
            raise ValueError(f"reward.shaping_scale must be in (0, 1000], got {self.shaping_scale}")

    @property
    def is_default(self) -> bool:
        return self.shaping == "none" and self.shaping_scale == 1.0


@dataclass(frozen=True)
class SupervisionConfig:
    restarts: int = 3
    backoff: float = 0.5

    def __post_init__(self) -> None:
        if self.restarts < 0:
            raise ValueError(f"supervision.restarts must be >= 0, got {self.restarts}")
        if not 0 <= self.backoff <= 600:
            raise ValueError(f"supervision.backoff must be in [0, 600] s, got {self.backoff}")


@dataclass(frozen=True)
class RunSpec:
    run: RunConfig = field(default_factory=RunConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    learner: LearnerConfig = field(default_factory=WoLFPHCConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    snapshots: SnapshotConfig = field(default_factory=SnapshotConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    approximator: ApproximatorConfig = field(default_factory=ApproximatorConfig)
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)

    # -- derived --------------------------------------------------------------------------
    @property
    def checkpoint_every(self) -> int:
        """Episodes between checkpoints: ``snapshots.every`` episodes of every replica
        (``snapshots.every`` x ``world.replicas`` episodes of the run)."""
        return self.snapshots.every * self.world.replica_count

    def world_seed(self) -> int:
        return derive_seed(self.run.seed, "world", 0)

    def agent_seed(self, agent_id: int) -> int:
        return derive_seed(self.run.seed, "agent", agent_id)

    def shaping(self) -> PotentialShaping | None:
        """The training schedule's reward shaping (``world.episodes.Lockstep``), or None."""
        if self.reward.shaping == "none":
            return None
        return PotentialShaping(self.learner.gamma, self.reward.shaping_scale)

    def __post_init__(self) -> None:
        if self.reward.shaping != "none" and self.world.kind not in ("arena", "ros2"):
            raise ValueError(
                f"reward.shaping = {self.reward.shaping!r} needs a world with a potential "
                f"(the arena), not {self.world.kind!r}"
            )

    def to_dict(self) -> dict:
        # [reward] left at its default is left out, and so is [learner] kind: a spec without
        # shaping, of the default learner, keeps the digest it had before they existed
        out = {
            f.name: _clean(asdict(getattr(self, f.name)))
            for f in fields(self)
            if not (f.name == "reward" and self.reward.is_default)
        }
        if kind_of(self.learner) != DEFAULT_KIND:
            out["learner"] = {"kind": kind_of(self.learner), **out["learner"]}
        return out

    def digest(self) -> str:
        """Content hash of the resolved spec (what world and agents must agree on)."""
        d = self.to_dict()
        if self.world.kind == "grid" and self.world.layout != "random":
            # obstacles is a random layout's count; beside a layout file it is that file's
            # own (resolved), and the digest keeps the 6 such specs always held, so that
            # every existing spec keeps its digest
            d["world"]["obstacles"] = RANDOM_OBSTACLES
        canon = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canon.encode()).hexdigest()[:16]

    def with_overrides(
        self, *, seed: int | None = None, episodes: int | None = None, name: str | None = None
    ) -> RunSpec:
        run = self.run
        try:
            run = replace(
                run,
                seed=run.seed if seed is None else seed,
                episodes=run.episodes if episodes is None else episodes,
                name=run.name if name is None else name,
            )
        except ValueError as exc:
            raise SpecError(str(exc)) from exc
        return replace(self, run=run)

    def to_toml(self) -> str:
        return dumps_toml(self.to_dict())


def _clean(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


def check_run_name(name: str) -> str:
    """A run name must work as a Zenoh key segment and a directory name (bus.keys rules)."""
    try:
        return check_run(name)
    except ValueError as exc:
        raise ValueError(f"{exc} (it becomes a Zenoh key segment and a directory name)") from None


def derive_seed(seed: int, role: str, index: int) -> int:
    """A 63-bit seed for one random generator of a run (world, agent i, ...)."""
    ss = np.random.SeedSequence(entropy=[seed, zlib.crc32(role.encode()), index])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


_SECTIONS = {
    "run": RunConfig,
    "world": WorldConfig,
    "learner": WoLFPHCConfig,  # the default kind's; [learner] kind chooses the class
    "reward": RewardConfig,
    "snapshots": SnapshotConfig,
    "evaluation": EvaluationConfig,
    "approximator": ApproximatorConfig,
    "supervision": SupervisionConfig,
}


def spec_from_dict(data: dict, source: str = "<spec>") -> RunSpec:
    unknown = set(data) - set(_SECTIONS)
    if unknown:
        raise SpecError(f"{source}: unknown table(s) {sorted(unknown)}; known: {list(_SECTIONS)}")
    parts = {}
    for name, cls in _SECTIONS.items():
        table = data.get(name, {})
        if not isinstance(table, dict):
            raise SpecError(f"{source}: [{name}] must be a table")
        where, extra = f"[{name}]", []
        if name == "learner":  # the kind names the config class, the rest are its keys
            table = dict(table)
            try:
                chosen = kind(table.pop("kind", DEFAULT_KIND))
            except ValueError as exc:
                raise SpecError(f"{source}: {exc}") from None
            cls, extra = chosen.config, ["kind"]
            if chosen.name != DEFAULT_KIND:
                where = f"[learner] of kind {chosen.name!r}"
        known = {f.name: f for f in fields(cls)}
        bad = set(table) - set(known)
        if bad:
            raise SpecError(
                f"{source}: unknown key(s) {sorted(bad)} in {where}; known: {extra + list(known)}"
            )
        for key, value in table.items():
            expected = known[key].type
            if not _type_ok(value, str(expected)):
                raise SpecError(f"{source}: {name}.{key} = {value!r} should be {expected}")
        try:
            parts[name] = cls(**table)
        except (TypeError, ValueError) as exc:
            raise SpecError(f"{source}: {exc}") from exc
    try:
        return RunSpec(**parts)
    except ValueError as exc:
        raise SpecError(f"{source}: {exc}") from exc


def _type_ok(value: object, annotation: str) -> bool:
    if isinstance(value, bool):
        return "bool" in annotation
    if isinstance(value, int):
        return "int" in annotation or "float" in annotation
    if isinstance(value, float):
        return "float" in annotation
    if isinstance(value, str):
        return "str" in annotation
    return False


def builtin_specs() -> list[str]:
    """The names of the specs that ship with wolfpack (``deploy/specs/*.toml``)."""
    d = resources.files("deploy") / "specs"
    return sorted(p.name.removesuffix(".toml") for p in d.iterdir() if p.name.endswith(".toml"))


def resolve_spec_path(name_or_path: str | Path) -> Path:
    """A spec by path, or a built-in one by name (``grid-paper``); SpecError naming both
    kinds if it is neither."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix != ".toml" and "/" not in str(name_or_path):
        res = resources.files("deploy") / "specs" / f"{name_or_path}.toml"
        if res.is_file():
            return Path(str(res))
    raise SpecError(
        f"spec not found: {name_or_path} (give a path or a built-in name: "
        f"{', '.join(builtin_specs())})"
    )


def load_spec(path: str | Path) -> RunSpec:
    """The spec in TOML file ``path``, or the built-in spec of that name (``grid-paper``,
    see :func:`builtin_specs`).  A layout file it names by a relative path is read from the
    spec file's directory; the resolved spec holds its absolute path."""
    p = resolve_spec_path(path)
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SpecError(f"{p}: not valid TOML: {exc}") from exc
    world = data.get("world")
    if isinstance(world, dict) and isinstance(world.get("layout"), str):
        world["layout"] = _layout_beside(world["layout"], p)
    spec = spec_from_dict(data, str(p))
    return _coerce_floats(_check_layout(spec, p))


def _layout_beside(layout: str, spec_file: Path) -> str:
    """A layout file named relative to the spec, as an absolute path (built-in names and
    absolute paths as they are)."""
    q = Path(layout)
    if q.is_absolute() or not (q.suffix == ".toml" or "/" in layout):
        return layout
    return str((spec_file.parent / q).resolve())


def _check_layout(spec: RunSpec, source: Path) -> RunSpec:
    """A spec naming a layout file that cannot be used fails when it is loaded; its
    ``obstacles`` (a random layout's count) is the layout file's own."""
    if spec.world.layout == "random":
        return spec
    try:
        layout = spec.world.load_layout()
    except (ValueError, FileNotFoundError) as exc:
        raise SpecError(f"{source}: world.layout = {spec.world.layout!r}: {exc}") from None
    count = spec.world.layout_obstacles(layout)
    if count is None or spec.world.obstacles == count:
        return spec
    # specs resolved before obstacles followed the layout say 6 (the random layouts')
    log.warning("%s: world.obstacles = %s is the layout's own, %d (obstacles sets a random "
                "layout's count only)", source, spec.world.obstacles, count)  # fmt: skip
    return replace(spec, world=replace(spec.world, obstacles=count))


def _coerce_floats(spec: RunSpec) -> RunSpec:
    """TOML writes 1 for 1.0; make float fields floats so digests do not depend on it."""
    ln = spec.learner
    ap = replace(spec.approximator, timeout=float(spec.approximator.timeout))
    sup = replace(spec.supervision, backoff=float(spec.supervision.backoff))
    learner = replace(ln, **{k: float(v) for k, v in asdict(ln).items()})
    reward = replace(spec.reward, shaping_scale=float(spec.reward.shaping_scale))
    return replace(spec, learner=learner, reward=reward, approximator=ap, supervision=sup)


def dumps_toml(data: dict) -> str:
    """A minimal TOML writer for specs: tables of scalars and lists of scalars."""
    out = []
    for table, items in data.items():
        out.append(f"[{table}]")
        for k, v in items.items():
            out.append(f"{k} = {_toml_value(v)}")
        out.append("")
    return "\n".join(out)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")
