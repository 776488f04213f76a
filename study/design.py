"""A study file: what to run, read and checked whole before anything runs.

::

    [study]
    name = "grid-learners"
    specs = ["grid-paper-trace"]     # built-in names (deploy/specs) or paths from this file
    seeds = [0, 1, 2]                # a list of ints, or {from = 0, count = 20}
    episodes = 100                   # the budget: training episodes of every run
    description = "..."              # optional, copied into study.md

    [set]                            # overrides of every cell (dotted spec keys)
    learner.trace_lambda = 0.5
    unset = ["world.tests_share"]    # keys to leave at the world's default

    [sweep]                          # one list per key; the cells are the product
    learner.kind = ["q", "phc", "hysteretic", "wolf-phc"]

    [variants.trace]                 # named sets of overrides, each a cell (times the sweep)
    learner.epsilon_decay = 1.0

    [first_phase]                    # greedy check during training (eq. 26)
    every = 1                        # episodes between checks
    starts = "reference"             # the training start, or a start set of the world

    [second_phase]                   # after training, from held-out starts
    sets = ["bottom-row"]
    methods = ["qtable", "kernel", "mlp"]      # or named ones, [second_phase.method.NAME]
    policies = ["greedy", "sample"]            # agents.choice: greedy, sample, epsilon-greedy
    epsilon = 0.05

    [second_phase.method.kernel-ours]          # model (kernel | mlp), options, ask, escape,
    model = "kernel"                           # informed (fit on informed samples only)
    options = {mode = "q", bandwidth = 1.0}

    [compare]
    baseline = "learner.kind=wolf-phc"         # P(baseline beats every other cell)
    pairs = [["learner.kind=q", "learner.kind=phc"]]

Cells are specs x variants x sweep values; runs are cells x seeds.  Every cell's spec is
resolved (the spec file with the overrides) and validated here, so a bad study file (an
unknown key, an empty sweep, seeds that are not ints, an override the spec does not have, a
value the spec refuses) is one :class:`StudyError` naming the file and line, before any run.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
import tempfile
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from agents.choice import parse_choice
from deploy.spec import RunSpec, SpecError, dumps_toml, load_spec

MODELS = ("kernel", "mlp")
ASKS = ("unvisited", "uninformed")
RESERVED = {"run.seed": "[study] seeds", "run.episodes": "[study] episodes", "run.name": None}
MAX_SEEDS = 10_000


class StudyError(ValueError):
    """A study file that cannot be run: ``FILE:LINE: what``."""


@dataclass(frozen=True)
class Method:
    """How robots are helped where their table does not know a state, in the second phase:
    ``model`` None (the tables alone), ``kernel`` or ``mlp`` fitted on the final snapshots
    with ``options``; ``ask`` (None: the spec's); ``escape``: the loop escape (not eq. 26);
    ``informed``: fit on the informed samples only (``approximator.data.informed``)."""

    name: str
    model: str | None = None
    options: dict | None = None
    ask: str | None = None
    escape: bool = False
    informed: bool = False

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "model": self.model,
            "options": self.options,
            "ask": self.ask,
            "escape": self.escape,
            "informed": self.informed,
        }


@dataclass(frozen=True)
class FirstPhase:
    """``by``: the tables also count the seeds whose greedy policy first delivered within
    this many episodes (the paper's 24 trials, say)."""

    every: int = 1
    starts: str = "reference"
    by: int | None = None


@dataclass(frozen=True)
class SecondPhase:
    sets: tuple[str, ...]
    methods: tuple[Method, ...]
    policies: tuple[str, ...] = ("greedy",)
    epsilon: float = 0.05


@dataclass(frozen=True)
class Cell:
    """One spec with one choice of overrides: ``overrides`` as (dotted key, value) pairs,
    ``spec_text`` the resolved spec (TOML; its run.seed and run.episodes are the study's
    first seed and budget: every run sets its own seed)."""

    id: str
    label: str
    spec_name: str
    variant: str | None
    overrides: tuple[tuple[str, object], ...]
    spec_text: str
    digest: str

    def value(self, key: str):
        return dict(self.overrides).get(key)

    def matches(self, selector: str) -> bool:
        """``key=value`` (an override), a variant's name, a spec's name or the cell's id."""
        if "=" in selector:
            key, _, want = selector.partition("=")
            got = dict(self.overrides).get(key.strip())
            return got is not None and _text(got) == want.strip()
        return selector in (self.variant, self.spec_name, self.id)


@dataclass(frozen=True)
class Study:
    name: str
    path: Path
    description: str
    cells: tuple[Cell, ...]
    seeds: tuple[int, ...]
    episodes: int
    first_phase: FirstPhase | None
    second_phase: SecondPhase | None
    baseline: str | None = None
    pairs: tuple[tuple[str, str], ...] = ()
    swept: tuple[str, ...] = field(default=())  # the keys that vary between cells

    def runs(self) -> list[tuple[Cell, int]]:
        """Seed by seed, every cell of a seed together: a study stopped early has its cells
        at (nearly) the same seeds, so what it kept compares cell with cell."""
        return [(c, s) for s in self.seeds for c in self.cells]

    def checks(self) -> dict:
        """What every run measures (part of a result's key: a changed check reruns)."""
        fp, sp = self.first_phase, self.second_phase
        return {
            "first_phase": None if fp is None else {"every": fp.every, "starts": fp.starts},
            # (fp.by only changes the tables, not what runs measure)
            "second_phase": None
            if sp is None
            else {
                "sets": list(sp.sets),
                "methods": [m.to_dict() for m in sp.methods],
                "policies": list(sp.policies),
                "epsilon": sp.epsilon,
            },
        }

    def cell(self, selector: str) -> Cell:
        found = [c for c in self.cells if c.matches(selector)]
        if len(found) != 1:
            raise StudyError(f"{self.path}: {selector!r} names {len(found)} cells, not one")
        return found[0]


# -- reading -----------------------------------------------------------------------------------
_TABLES = {
    "study": {"name", "specs", "seeds", "episodes", "description"},
    "set": None,
    "sweep": None,
    "variants": None,
    "first_phase": {"every", "starts", "by"},
    "second_phase": {"sets", "methods", "policies", "epsilon", "method"},
    "compare": {"baseline", "pairs"},
}
_METHOD_KEYS = {"model", "options", "ask", "escape", "informed"}


def load_study(path: str | Path) -> Study:
    """Read and check a study file (:class:`StudyError` naming the line of what is wrong)."""
    p = Path(path)
    if not p.is_file():
        raise StudyError(f"study file not found: {p}")
    text = p.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{p}: not valid TOML: {exc}") from None
    return _Reader(p, text, data).study()


class _Reader:
    def __init__(self, path: Path, text: str, data: dict) -> None:
        self.path, self.data = path, data
        self.lines = key_lines(text)

    def fail(self, key: str, message: str):
        """A StudyError at the line of dotted ``key`` (its table's, else the file)."""
        line = self.line(key)
        where = f"{self.path}:{line}" if line else str(self.path)
        raise StudyError(f"{where}: {message}")

    def line(self, key: str) -> int | None:
        while key:
            if key in self.lines:
                return self.lines[key]
            key = key.rpartition(".")[0]
        return None

    # -- tables ---------------------------------------------------------------------------------
    def study(self) -> Study:
        d = self.data
        for name in d:
            if name not in _TABLES:
                self.fail(name, f"unknown table [{name}]; known: {', '.join(_TABLES)}")
            if not isinstance(d[name], dict):
                self.fail(name, f"{name} must be a table")
        for name, keys in _TABLES.items():
            if keys is not None:
                for k in d.get(name, {}):
                    if k not in keys:
                        self.fail(
                            f"{name}.{k}",
                            f"unknown key {k!r} in [{name}]; known: {', '.join(sorted(keys))}",
                        )
        head = d.get("study")
        if head is None:
            self.fail("", "no [study] table (name, specs, seeds, episodes)")
        name = self._str("study.name", head.get("name"))
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", name):
            self.fail("study.name", f"study.name {name!r}: letters, digits, '.', '_', '-'")
        seeds = self._seeds(head.get("seeds"))
        episodes = head.get("episodes")
        if not isinstance(episodes, int) or isinstance(episodes, bool) or episodes < 1:
            self.fail("study.episodes", f"study.episodes must be an int >= 1, got {episodes!r}")
        specs = head.get("specs")
        if isinstance(specs, str):
            specs = [specs]
        if not isinstance(specs, list) or not specs or not all(isinstance(s, str) for s in specs):
            self.fail(
                "study.specs",
                f"study.specs must be a non-empty list of spec names or paths, got {specs!r}",
            )
        first = self._first_phase(d.get("first_phase"))
        second = self._second_phase(d.get("second_phase"))
        if first is None and second is None:
            self.fail("", "no checks: give [first_phase] or [second_phase] (or both)")
        base = self._overrides("set", d.get("set", {}))
        sweep = self._sweep(d.get("sweep", {}))
        variants = self._variants(d.get("variants", {}))
        cells = self._cells(specs, base, variants, sweep, seeds[0], episodes, first, second)
        compare = d.get("compare", {})
        baseline = compare.get("baseline")
        pairs = compare.get("pairs", [])
        study = Study(
            name,
            self.path,
            str(head.get("description", "")),
            tuple(cells),
            tuple(seeds),
            episodes,
            first,
            second,
            swept=tuple(
                dict.fromkeys(k for c in cells for k, _ in c.overrides if _varies(cells, k))
            ),
        )
        if baseline is not None:
            self._selects(study, "compare.baseline", baseline)
        if not isinstance(pairs, list) or not all(
            isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p)
            for p in pairs
        ):
            self.fail("compare.pairs", "compare.pairs must be a list of [cell, cell] pairs")
        for a, b in pairs:
            self._selects(study, "compare.pairs", a)
            self._selects(study, "compare.pairs", b)
        return Study(
            **{**study.__dict__, "baseline": baseline, "pairs": tuple((a, b) for a, b in pairs)}
        )

    def _selects(self, study: Study, key: str, selector) -> None:
        if not isinstance(selector, str):
            self.fail(key, f"{key}: a cell is named by a string, got {selector!r}")
        n = sum(c.matches(selector) for c in study.cells)
        if n != 1:
            self.fail(
                key,
                f"{key}: {selector!r} names {n} cells, not one (give key=value, a "
                f"variant, a spec or a cell id)",
            )

    def _str(self, key: str, v) -> str:
        if not isinstance(v, str) or not v:
            self.fail(key, f"{key} must be a non-empty string, got {v!r}")
        return v

    def _seeds(self, v) -> list[int]:
        key = "study.seeds"
        if isinstance(v, dict):
            start, count = v.get("from", 0), v.get("count")
            if set(v) - {"from", "count"} or not all(
                isinstance(x, int) and not isinstance(x, bool) for x in (start, count)
            ):
                self.fail(key, f"study.seeds as a table is {{from = INT, count = INT}}, got {v!r}")
            v = list(range(start, start + count))
        if not isinstance(v, list) or not v:
            self.fail(key, f"study.seeds must be a non-empty list of ints, got {v!r}")
        bad = [x for x in v if not isinstance(x, int) or isinstance(x, bool)]
        if bad:
            self.fail(key, f"study.seeds must be ints: {bad[0]!r} is not")
        if any(not 0 <= x < 2**63 for x in v) or len(set(v)) != len(v) or len(v) > MAX_SEEDS:
            self.fail(key, f"study.seeds must be distinct ints in [0, 2^63), at most {MAX_SEEDS}")
        return v

    def _first_phase(self, t) -> FirstPhase | None:
        if t is None:
            return None
        every, starts = t.get("every", 1), t.get("starts", "reference")
        by = t.get("by")
        for key, v in (("every", every), ("by", 1 if by is None else by)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                self.fail(f"first_phase.{key}", f"first_phase.{key} must be an int >= 1, got {v!r}")
        return FirstPhase(every, self._str("first_phase.starts", starts), by)

    def _second_phase(self, t) -> SecondPhase | None:
        if t is None:
            return None
        sets = t.get("sets")
        if isinstance(sets, str):
            sets = [sets]
        if not isinstance(sets, list) or not sets or not all(isinstance(s, str) for s in sets):
            self.fail(
                "second_phase.sets",
                f"second_phase.sets must be a non-empty list of start sets, got {sets!r}",
            )
        named = t.get("method", {})
        methods = []
        for m in t.get("methods", ["qtable"]) if isinstance(t.get("methods", []), list) else [0]:
            if not isinstance(m, str):
                self.fail("second_phase.methods", "second_phase.methods must be names")
            methods.append(self._method(m, named.get(m)))
        if not methods or len({m.name for m in methods}) != len(methods):
            self.fail("second_phase.methods", "second_phase.methods must be distinct, at least one")
        for extra in set(named) - {m.name for m in methods}:
            self.fail(
                f"second_phase.method.{extra}",
                f"method {extra!r} is defined but not in second_phase.methods",
            )
        policies = t.get("policies", ["greedy"])
        if not isinstance(policies, list) or not policies:
            self.fail("second_phase.policies", "second_phase.policies must be a non-empty list")
        epsilon = t.get("epsilon", 0.05)
        if not isinstance(epsilon, int | float) or isinstance(epsilon, bool):
            self.fail(
                "second_phase.epsilon", f"second_phase.epsilon must be a number, got {epsilon!r}"
            )
        for p in policies:
            try:
                parse_choice(p, float(epsilon))
            except (TypeError, ValueError) as exc:
                self.fail("second_phase.policies", f"second_phase.policies: {exc}")
        if len(set(policies)) != len(policies):
            self.fail("second_phase.policies", "second_phase.policies must be distinct")
        return SecondPhase(tuple(sets), tuple(methods), tuple(policies), float(epsilon))

    def _method(self, name: str, t) -> Method:
        key = f"second_phase.method.{name}"
        if t is None:
            if name == "qtable":
                return Method("qtable")
            if name in MODELS:
                return Method(name, model=name)
            self.fail(
                "second_phase.methods",
                f"method {name!r}: qtable, kernel, mlp, or one defined in [{key}]",
            )
        bad = set(t) - _METHOD_KEYS
        if bad:
            self.fail(
                f"{key}.{sorted(bad)[0]}",
                f"unknown key {sorted(bad)[0]!r} in [{key}]; "
                f"known: {', '.join(sorted(_METHOD_KEYS))}",
            )
        model = t.get("model")
        if model is not None and model not in MODELS:
            self.fail(
                f"{key}.model",
                f"{key}.model must be kernel or mlp (or absent: the tables alone), got {model!r}",
            )
        options = t.get("options")
        if options is not None and (not isinstance(options, dict) or model is None):
            self.fail(f"{key}.options", f"{key}.options: a table, for a model")
        ask = t.get("ask")
        if ask is not None and ask not in ASKS:
            self.fail(f"{key}.ask", f"{key}.ask must be one of {ASKS}, got {ask!r}")
        for flag in ("escape", "informed"):
            if not isinstance(t.get(flag, False), bool):
                self.fail(f"{key}.{flag}", f"{key}.{flag} must be true or false")
        if options is not None:
            from approximator.models import ModelError, build_model

            try:
                build_model(model, options)
            except (ModelError, TypeError, ValueError) as exc:
                self.fail(f"{key}.options", f"{key}.options: {exc}")
        return Method(
            name, model, options, ask, bool(t.get("escape", False)), bool(t.get("informed", False))
        )

    # -- overrides ------------------------------------------------------------------------------
    def _overrides(self, where: str, table: dict) -> dict[str, object]:
        """A table of overrides as {dotted key: value} (TOML dotted and quoted keys alike);
        ``unset`` lists keys to drop."""
        out: dict[str, object] = {}
        for key, v in flatten(table).items():
            if key == "unset":
                if not isinstance(v, list) or not all(isinstance(k, str) for k in v):
                    self.fail(f"{where}.unset", f"{where}.unset must be a list of spec keys")
                for k in v:
                    out[k] = None
                continue
            out[key] = v
        for key in out:
            self._check_key(f"{where}.{key}", key)
        return out

    def _check_key(self, line_key: str, key: str) -> None:
        if key in RESERVED:
            instead = RESERVED[key]
            self.fail(
                line_key,
                f"{key} is the study's to set"
                + (
                    f": use {instead}"
                    if instead
                    else " (every run is named after its cell and seed)"
                ),
            )
        _, _, name = key.partition(".")
        if not name or "." in name:
            self.fail(line_key, f"{key!r} is not a spec key (section.key, e.g. learner.alpha)")

    def _sweep(self, table: dict) -> dict[str, list]:
        out = {}
        for key, values in flatten(table).items():
            self._check_key(f"sweep.{key}", key)
            if not isinstance(values, list):
                self.fail(f"sweep.{key}", f"sweep.{key} must be a list of values, got {values!r}")
            if not values:
                self.fail(f"sweep.{key}", f"sweep.{key} is empty: a sweep needs values")
            if len({_text(v) for v in values}) != len(values):
                self.fail(f"sweep.{key}", f"sweep.{key} repeats a value")
            out[key] = values
        return out

    def _variants(self, table: dict) -> dict[str, dict]:
        out = {}
        for name, t in table.items():
            if not isinstance(t, dict):
                self.fail(f"variants.{name}", f"[variants.{name}] must be a table of overrides")
            if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._+-]*", name):
                self.fail(f"variants.{name}", f"variant name {name!r}: letters, digits, . _ + -")
            out[name] = self._overrides(f"variants.{name}", t)
        return out

    def _cells(self, specs, base, variants, sweep, seed, episodes, first, second) -> list[Cell]:
        cells: list[Cell] = []
        spec_files = []
        for i, s in enumerate(specs):
            try:
                spec_files.append((s, resolve_spec(s, self.path.parent)))
            except StudyError as exc:
                self.fail("study.specs", f"study.specs[{i}]: {exc}")
        keys = list(sweep)
        combos = list(itertools.product(*(sweep[k] for k in keys))) or [()]
        for spec_name, spec_path in spec_files:
            spec = load_spec(spec_path)
            base_dict = spec.to_dict()
            for variant, vover in variants.items() or [(None, {})]:
                for combo in combos:
                    over = {**base, **vover, **dict(zip(keys, combo, strict=True))}
                    where = {
                        **{k: f"set.{k}" for k in base},
                        **{k: f"variants.{variant}.{k}" for k in vover},
                        **{k: f"sweep.{k}" for k in keys},
                    }
                    resolved = self._resolve(spec_name, base_dict, over, where, seed, episodes)
                    self._check_checks(resolved, first, second, spec_name)
                    shown = [(k, v) for k, v in zip(keys, combo, strict=True)]
                    cells.append(
                        self._cell(spec_name, variant, over, shown, resolved, len(spec_files) > 1)
                    )
        ids = [c.id for c in cells]
        if len(set(ids)) != len(ids):
            self.fail("sweep", "two cells resolve to the same spec")
        return cells

    def _resolve(self, spec_name, base_dict, over, where, seed, episodes) -> RunSpec:
        """The spec with ``over`` applied; an error is put at the line of the override it
        names (the last one if it names none)."""
        d = json.loads(json.dumps(base_dict))
        for key, value in over.items():
            section, _, name = key.partition(".")
            if section not in _spec_sections():
                self.fail(
                    where[key],
                    f"{key}: a spec has no [{section}] table; it has "
                    f"{', '.join(sorted(_spec_sections()))}",
                )
            table = d.setdefault(section, {})
            if value is None:
                table.pop(name, None)
            else:
                table[name] = value
        _fit_learner(d, over)
        d["run"] = {**d.get("run", {}), "seed": seed, "episodes": episodes}
        try:
            return spec_text(d)
        except SpecError as exc:
            why = _why(exc)
            named = [
                k
                for k in over
                if k in why or re.search(rf"\b{re.escape(k.partition('.')[2])}\b", why)
            ]
            key = named[0] if named else (list(over)[-1] if over else None)
            value = f" = {_text(over[key])}" if key and over[key] is not None else ""
            self.fail(
                where[key] if key else "study.specs",
                f"{key or 'the spec'}{value} in {spec_name}: {why}",
            )

    def _check_checks(self, spec: RunSpec, first, second, spec_name) -> None:
        from deploy.starts import start_sets

        env = spec.world.build(spec.world_seed())
        have = start_sets(env)
        if first is not None and first.starts != "reference" and first.starts not in have:
            self.fail(
                "first_phase.starts",
                f"first_phase.starts {first.starts!r}: the "
                f"{env.kind} world of {spec_name} has 'reference' and {have}",
            )
        if second is not None:
            for s in second.sets:
                if s not in have:
                    self.fail(
                        "second_phase.sets",
                        f"second_phase.sets: the {env.kind} world of "
                        f"{spec_name} has no start set {s!r}; it has {have}",
                    )

    def _cell(self, spec_name, variant, over, shown, spec: RunSpec, many_specs) -> Cell:
        parts = ([spec_name] if many_specs else []) + ([variant] if variant else [])
        parts += [f"{k}={_text(v)}" for k, v in shown]
        label = ", ".join(parts) or spec_name
        text = spec.with_overrides(name=_run_name(label)).to_toml()
        digest = hashlib.sha256(text.encode()).hexdigest()[:10]
        slug = _slug("-".join([variant or "", *(_text(v) for _, v in shown)]).strip("-"))
        cell_id = f"{slug[:40]}-{digest[:6]}" if slug else digest[:8]
        return Cell(
            cell_id, label, spec_name, variant, tuple((k, v) for k, v in over.items()), text, digest
        )


# -- helpers -----------------------------------------------------------------------------------
def resolve_spec(name: str, base: Path) -> Path:
    """A spec path (relative to the study file's folder, or as given) or a built-in name."""
    for p in (base / name, Path(name)):
        if p.is_file():
            return p
    res = resources.files("deploy") / "specs" / f"{name}.toml"
    if res.is_file():
        return Path(str(res))
    raise StudyError(f"spec not found: {name!r} (a path from the study file, or a built-in name)")


def spec_text(d: dict) -> RunSpec:
    """A spec from its dict as ``load_spec`` reads a file (layout checked, floats as floats)."""
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "spec.toml"
        p.write_text(dumps_toml(d))
        return load_spec(p)


def _fit_learner(d: dict, over: dict) -> None:
    """An override of ``learner.kind`` keeps the spec's learner keys the new kind shares
    (alpha, gamma, epsilon and its schedule, the trace) and drops the ones it does not have
    (WoLF-PHC's delta_win and delta_lose for ``q``), unless the study sets them itself (then
    the spec says they are unknown)."""
    from dataclasses import fields

    from learner.registry import kind

    name = over.get("learner.kind")
    if not isinstance(name, str):
        return
    try:
        keys = {f.name for f in fields(kind(name).config)}
    except ValueError:
        return  # the spec names the known kinds in its error
    table = d.get("learner", {})
    for key in list(table):
        if key != "kind" and key not in keys and f"learner.{key}" not in over:
            del table[key]


def _spec_sections() -> set[str]:
    return set(RunSpec.__dataclass_fields__)


def _why(exc: Exception) -> str:
    """A SpecError's reason without the temporary file's name."""
    msg = str(exc)
    return msg.split(": ", 1)[1] if msg.startswith(("/", tempfile.gettempdir())) else msg


def flatten(table: dict, prefix: str = "") -> dict[str, object]:
    """Nested tables as dotted keys (``learner.kind = 1`` and ``"learner.kind" = 1`` alike)."""
    out: dict[str, object] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _varies(cells: list[Cell], key: str) -> bool:
    return len({_text(c.value(key)) for c in cells}) > 1


def _text(v) -> str:
    return json.dumps(v) if not isinstance(v, str) else v


def _run_name(label: str) -> str:
    """A cell's run name (a Zenoh key segment and a directory name: letters, digits, _ . -)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", label).strip("-.")[:50] or "cell"


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", s).strip("-")


_KEY = re.compile(
    r"""\s*((?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*')(?:\s*\.\s*(?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*'))*)\s*="""
)
_HEADER = re.compile(r"\s*\[\s*([^\[\]]+?)\s*\]\s*(?:#.*)?$")


def key_lines(text: str) -> dict[str, int]:
    """Where each key and table of a TOML text is (1-based line), by dotted name: tomllib
    gives no line numbers, so errors find theirs here.  Quoted parts count as one part each
    when found and are joined with dots, so ``"learner.kind"`` and ``learner.kind`` under
    ``[sweep]`` are both ``sweep.learner.kind``."""
    out: dict[str, int] = {}
    table = ""
    for n, line in enumerate(text.splitlines(), 1):
        h = _HEADER.match(line)
        if h:
            table = ".".join(_parts(h.group(1)))
            out.setdefault(table, n)
            continue
        m = _KEY.match(line)
        if m:
            key = ".".join([table, *_parts(m.group(1))] if table else _parts(m.group(1)))
            out.setdefault(key, n)
    return out


def _parts(dotted: str) -> list[str]:
    parts = re.findall(r'"[^"]*"|\'[^\']*\'|[^.\s]+', dotted)
    return [p[1:-1] if p[:1] in "\"'" else p for p in parts]
