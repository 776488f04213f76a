"""Lines of Python per top-level package at some commits, read from git (no checkout needed).

Run from the project root::

    python bench/line_counts.py c6b12c2 383f627 main
    python bench/line_counts.py --count code 61e91f8 8535772 331b330

Three counts a file: ``raw`` (every line, what ``wc -l`` gives), ``sloc`` (lines holding a
token other than a comment: blank and comment-only lines left out, docstrings kept) and
``code`` (``sloc`` without the lines of module, class and function docstrings).  Product code
is the packages below (``.py`` files only); ``tests/`` and ``bench/`` are listed beside it;
``docs/`` is counted as raw lines of its ``.md`` pages.  Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import ast
import io
import subprocess
import tokenize
from collections import defaultdict

PACKAGES = ("world", "learner", "agents", "approximator", "bus", "storage", "viewer", "deploy",
            "study")  # fmt: skip
COUNTS = ("raw", "sloc", "code")
_NOT_CODE = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
             tokenize.ENDMARKER}  # fmt: skip


def tree_files(rev: str) -> list[tuple[str, str]]:
    """(path, blob id) of every file at ``rev``."""
    out = subprocess.run(["git", "ls-tree", "-r", rev], capture_output=True, text=True,
                         check=True).stdout  # fmt: skip
    files = []
    for line in out.splitlines():
        meta, path = line.split("\t", 1)
        _, kind, sha = meta.split()
        if kind == "blob":
            files.append((path, sha))
    return files


def blob_texts(shas: list[str]) -> dict[str, str]:
    """The text of each blob, through one ``git cat-file --batch``."""
    proc = subprocess.Popen(["git", "cat-file", "--batch"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE)  # fmt: skip
    texts = {}
    for sha in shas:
        proc.stdin.write(f"{sha}\n".encode())
        proc.stdin.flush()
        size = int(proc.stdout.readline().split()[2])
        texts[sha] = proc.stdout.read(size).decode("utf-8", "replace")
        proc.stdout.read(1)
    proc.stdin.close()
    proc.wait()
    return texts


def line_counts(src: str) -> dict[str, int]:
    """``raw``, ``sloc`` and ``code`` lines of one Python source."""
    sloc: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type not in _NOT_CODE:
            sloc.update(range(tok.start[0], tok.end[0] + 1))
    doc: set[int] = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            first = node.body[0] if node.body else None
            if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
                    and isinstance(first.value.value, str)):  # fmt: skip
                doc.update(range(first.lineno, first.end_lineno + 1))
    return {"raw": len(src.splitlines()), "sloc": len(sloc), "code": len(sloc - doc)}


def measure(rev: str) -> dict[str, dict[str, int]]:
    """Counts per top-level folder at ``rev`` (``docs`` as raw lines of its pages)."""
    files = tree_files(rev)
    py = [(p, s) for p, s in files if p.endswith(".py") and "/" in p]
    pages = [(p, s) for p, s in files if p.startswith("docs/") and p.endswith(".md")]
    texts = blob_texts([s for _, s in py + pages])
    totals: dict[str, dict[str, int]] = defaultdict(lambda: dict.fromkeys(COUNTS, 0))
    for path, sha in py:
        for k, v in line_counts(texts[sha]).items():
            totals[path.split("/", 1)[0]][k] += v
    for key in PACKAGES:
        for k in COUNTS:
            totals["= product"][k] += totals[key][k]
    totals["docs"] = dict.fromkeys(COUNTS, sum(len(texts[s].splitlines()) for _, s in pages))
    return totals


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Lines of Python per package at some commits (raw, sloc, code), as a "
        "Markdown table.",
        epilog="Run from the project root (any checkout of the repository).",
    )
    p.add_argument("revs", nargs="+", help="commits to count (any git revision)")
    p.add_argument("--count", choices=COUNTS, default="raw", help="which count (default raw)")
    args = p.parse_args(argv)
    counts = {rev: measure(rev) for rev in args.revs}
    print("| package | " + " | ".join(args.revs) + " |")
    print("|---|" + "---:|" * len(args.revs))
    for key in (*PACKAGES, "= product", "tests", "bench", "docs"):
        print(f"| {key} | " + " | ".join(f"{counts[r][key][args.count]:,}" for r in args.revs)
              + " |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
