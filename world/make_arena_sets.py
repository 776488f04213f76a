"""Writes the arena's committed held-out sets (:mod:`world.arena_sets`) for built-in rooms:
``python -m world.make_arena_sets paper`` rewrites ``world/arenas/paper.eval.json``.  Apart from
:mod:`world.arena_sets` because drawing the sets needs an :class:`world.arena.Arena`, which
itself reads the committed file."""

from __future__ import annotations

import sys
from pathlib import Path

from world.arena import Arena, load_arena
from world.arena_sets import builtin_file, dumps, make_sets


def main(argv: list[str]) -> int:
    for name in argv or ["paper"]:
        env = Arena(load_arena(name), 2)
        path = Path(str(builtin_file(name)))
        path.write_text(dumps(make_sets(env)))
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
