"""The arena's held-out evaluation sets, committed as files (``world/arenas/<name>.eval.json``)
so that every run, study and commit evaluates on exactly the same starts.

* ``tests``: Table 2's three tests (the layout's ``[starts]``);
* ``perturbed``: each test moved by up to :data:`PERTURB_MM` (uniform in a disc) and turned by
  up to :data:`PERTURB_DEG` degrees, robot by robot, :data:`PERTURBED_PER_TEST` times each
  (30 starts for Table 2), drawn from :func:`held_out_rng` of :data:`PERTURB_SEED`; a draw
  that leaves a robot's rim under :data:`MIN_GAP_MM` from anything is drawn again;
* ``random``: :data:`RANDOM_COUNT` random starts with arena-paper's rule (rims 210 mm from
  walls, obstacles and the box, 410 mm apart, headings uniform), from :func:`held_out_rng`
  of :data:`RANDOM_SEED`: a generator no training run can draw from (see there);
* ``<set>-noisy``: the same starts in a world with :data:`NOISY` sensor noise (10 mm on the
  ranges and d, 5 degrees on the bearing): evaluation only, the training world keeps its own.

The sets and noise are ours (the paper shows three pictures, no test sets).  A test
regenerates the file and compares; ``python -m world.make_arena_sets paper`` rewrites it.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from typing import Any

import numpy as np

from world.base import Start

PERTURB_MM = 30.0
PERTURB_DEG = 10.0
PERTURBED_PER_TEST = 10
PERTURB_SEED = 140_001
RANDOM_COUNT = 100
RANDOM_SEED = 140_002
MIN_GAP_MM = 5.0
NOISY = {"sensor_noise": 10.0, "bearing_noise": 5.0}
NOISY_SUFFIX = "-noisy"
HELD_OUT = ("tests", "perturbed", "random")
# the spawn key of the held-out sets' generators (:func:`held_out_rng`): "HELD" in ASCII
HELD_OUT_KEY = 0x48454C44


def held_out_rng(seed: int) -> np.random.Generator:
    """A held-out set's generator: ``SeedSequence(seed, spawn_key=(HELD_OUT_KEY,))``.

    Training draws its starts from ``default_rng(seed)`` or ``default_rng([seed, episode])``
    (:class:`world.arena.Arena`, seeds and episode numbers below 2**64): entropy of at most
    four 32-bit words and no spawn key.  numpy pads a spawn-keyed entropy to four words and
    appends the key, so this one is five words, [seed, 0, 0, 0, key]: no training seed and
    episode reproduce it.  (Plain seeds could: numpy reads ``default_rng([140002, 0])`` as
    ``default_rng(140002)``, so an arena seeded 140002 drew the random set in training.)"""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(HELD_OUT_KEY,)))


def perturbed_starts(env: Any, tests: tuple[Start, ...], rng: np.random.Generator) -> list[Start]:
    """:data:`PERTURBED_PER_TEST` perturbed copies of every test, test by test."""
    out: list[Start] = []
    for test in tests:
        made = 0
        while made < PERTURBED_PER_TEST:
            poses = []
            for x, y, *rest in test:
                heading = rest[0] if rest else 90.0
                r = PERTURB_MM * math.sqrt(float(rng.random()))
                a = float(rng.uniform(0.0, 2 * math.pi))
                dh = float(rng.uniform(-PERTURB_DEG, PERTURB_DEG))
                poses.append(
                    (round(x + r * math.cos(a), 3), round(y + r * math.sin(a), 3),
                     round((heading + dh) % 360.0, 3))
                )  # fmt: skip
            start = tuple(poses)
            if env.is_free(start, MIN_GAP_MM):
                out.append(start)
                made += 1
    return out


def random_starts(env: Any, rng: np.random.Generator) -> list[Start]:
    """:data:`RANDOM_COUNT` starts with the 210 mm rule (``Arena.random_start``'s default)."""
    return [
        tuple(tuple(round(c, 3) for c in p) for p in env.random_start(rng))
        for _ in range(RANDOM_COUNT)
    ]


def make_sets(env: Any) -> dict[str, Any]:
    """The file's content for ``env``'s layout (``env``: a :class:`world.arena.Arena`)."""
    tests = env.test_starts()
    sets: dict[str, Any] = {
        "tests": {"how": "Table 2's tests", "starts": [[list(p) for p in s] for s in tests]},
    }
    if tests:
        sets["perturbed"] = {
            "how": f"each test, each robot moved up to {PERTURB_MM:g} mm and turned up to "
            f"{PERTURB_DEG:g} degrees, {PERTURBED_PER_TEST} per test",
            "seed": PERTURB_SEED,
            "spawn_key": HELD_OUT_KEY,
            "starts": [
                [list(p) for p in s]
                for s in perturbed_starts(env, tests, held_out_rng(PERTURB_SEED))
            ],
        }
    sets["random"] = {
        "how": "rims 210 mm from walls, obstacles and the box, 410 mm apart, headings uniform",
        "seed": RANDOM_SEED,
        "spawn_key": HELD_OUT_KEY,
        "starts": [[list(p) for p in s] for s in random_starts(env, held_out_rng(RANDOM_SEED))],
    }
    return {
        "arena": env.layout.name,
        "agents": env.n_agents,
        "made_by": f"python -m world.make_arena_sets {env.layout.name}",
        "sets": sets,
        "noisy": {"suffix": NOISY_SUFFIX, **NOISY},
    }


def dumps(content: dict) -> str:
    """The file's text: one start a line."""
    marks: dict[str, str] = {}
    sets = {}
    for name, v in content["sets"].items():
        lines = []
        for k, s in enumerate(v["starts"]):
            mark = f"@{name}:{k}@"
            marks[json.dumps(mark)] = json.dumps(s)
            lines.append(mark)
        sets[name] = {**v, "starts": lines}
    text = json.dumps({**content, "sets": sets}, indent=1)
    for mark, start in marks.items():
        text = text.replace(mark, start)
    return text + "\n"


def builtin_file(name: str):
    """The committed file of the built-in arena ``name`` (may not exist)."""
    return resources.files("world") / "arenas" / f"{name}.eval.json"


def load_sets(name: str, n_agents: int) -> dict[str, tuple[Start, ...]] | None:
    """The committed sets of the built-in arena ``name`` for ``n_agents`` robots, or None."""
    res = builtin_file(name)
    if not res.is_file():
        return None
    content = json.loads(res.read_text())
    if content.get("agents") != n_agents:
        return None
    return {
        k: tuple(tuple(tuple(float(c) for c in p) for p in s) for s in v["starts"])
        for k, v in content["sets"].items()
    }
