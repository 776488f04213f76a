"""Layout files of the worlds: a built-in by name (a TOML file shipped in a folder of the
``world`` package: ``layouts/`` for the grid, ``arenas/`` for the arena) or a TOML file by
path.  Each world parses the text itself."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any


def builtin_names(folder: str) -> list[str]:
    """Names of the built-in layouts in ``world/<folder>/``."""
    files = resources.files("world") / folder
    return sorted(p.name.removesuffix(".toml") for p in files.iterdir() if p.name.endswith(".toml"))


def read_layout_toml(name_or_path: str | Path, folder: str, what: str) -> dict[str, Any]:
    """The TOML table of a built-in (``name_or_path`` a name in ``world/<folder>/``) or of a
    file (a path ending in ``.toml`` or one that exists); ``what`` names it in errors:
    FileNotFoundError for a missing file or an unknown name, ValueError for bad TOML."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise FileNotFoundError(f"{what} file not found: {p}")
        text = p.read_text()
    else:
        res = resources.files("world") / folder / f"{name_or_path}.toml"
        if not res.is_file():
            raise FileNotFoundError(
                f"no built-in {what} {str(name_or_path)!r}; built-ins: {builtin_names(folder)}"
            )
        text = res.read_text()
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} file {name_or_path}: {exc}") from None
