"""The README is a front page and the manual lives in docs/: every relative link and image of
README.md and docs/*.md points to a file that exists (and, for `page.md#anchor`, to a heading
of that page, by GitHub's slug rules); the README stays short; every page links back to it and
is linked from it."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from conftest import ROOT

README = ROOT / "README.md"
DOCS = ROOT / "docs"
PAGES = [README, *sorted(DOCS.glob("*.md"))]
MAX_README_LINES = 260

FENCE = re.compile(r"^\s*(```|~~~)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.DOTALL)
# [text](target) and ![alt](target), with an optional "title"; targets have no spaces here.
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^()\s<>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_SRC = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=\"([^\"]+)\"", re.IGNORECASE)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: markup removed, lowercase, punctuation dropped (letters,
    digits, `_`, `-` and spaces stay), each space a `-`."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links and images: their text
    text = re.sub(r"<[^>]+>", "", text).lower()  # inline HTML
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def split(text: str) -> tuple[list[str], list[str]]:
    """(headings, prose paragraphs) of a Markdown page, fenced code left out."""
    headings: list[str] = []
    paragraphs: list[str] = []
    current: list[str] = []
    fence = None
    for line in text.splitlines():
        opened = FENCE.match(line)
        if fence is not None:
            if opened and opened.group(1) == fence:
                fence = None
            continue
        if opened:
            fence = opened.group(1)
            paragraphs.append(" ".join(current))
            current = []
            continue
        heading = HEADING.match(line)
        if heading:
            headings.append(heading.group(2))
        if not line.strip():
            paragraphs.append(" ".join(current))
            current = []
        else:
            current.append(line)
    paragraphs.append(" ".join(current))
    return headings, [p for p in paragraphs if p.strip()]


def anchors(page: Path) -> set[str]:
    """Every anchor GitHub gives the page's headings (repeats get -1, -2, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for heading in split(page.read_text(encoding="utf-8"))[0]:
        base = slug(heading)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(page: Path) -> list[str]:
    """The targets of every link and image in the page's prose (not in code)."""
    out = []
    for paragraph in split(page.read_text(encoding="utf-8"))[1]:
        prose = CODE_SPAN.sub("", paragraph)
        out += LINK.findall(prose) + HTML_SRC.findall(prose)
    return out


def local(target: str) -> bool:
    return not re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE)  # http:, mailto:, ...


def broken(page: Path) -> list[str]:
    problems = []
    for target in links(page):
        if not local(target):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.is_relative_to(ROOT):
            problems.append(f"{target}: outside the repository")
        elif not dest.exists():
            problems.append(f"{target}: no such file {dest.relative_to(ROOT)}")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{target}: no heading with anchor #{anchor} in {dest.name}")
    return problems


def test_github_slugs_of_headings_we_link_to():
    assert slug("The paper's second phase, measured") == "the-papers-second-phase-measured"
    assert slug("Reproducing the first phase (section 4.1)") == (
        "reproducing-the-first-phase-section-41"
    )
    assert slug("Dependencies: the lock") == "dependencies-the-lock"
    assert slug("The viewer (`python bench/viewer_overhead.py`, 3 rounds, 11 min)") == (
        "the-viewer-python-benchviewer_overheadpy-3-rounds-11-min"
    )
    assert slug("A [linked](x.md) heading") == "a-linked-heading"


def test_the_checker_finds_broken_links_and_skips_code(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "b.md").write_text("# Be here\n\n## Twice\n\n## Twice\n")
    (tmp_path / "fig.png").write_bytes(b"")
    page = tmp_path / "a.md"
    page.write_text(
        "# A\n\n[ok](b.md#be-here) [ok](b.md#twice-1) ![ok](fig.png) [web](https://x.org/y)\n"
        "[gone](c.md) ![gone](nope.png) [bad](b.md#nowhere) [self](#a) [self](#b)\n"
        "`[code](span.md)`\n\n```\n[fenced](block.md)\n# not a heading\n```\n"
    )
    assert broken(page) == [
        "c.md: no such file c.md",
        "nope.png: no such file nope.png",
        "b.md#nowhere: no heading with anchor #nowhere in b.md",
        "#b: no heading with anchor #b in a.md",
    ]


@pytest.mark.parametrize("page", PAGES, ids=[p.relative_to(ROOT).as_posix() for p in PAGES])
def test_every_relative_link_and_image_resolves(page):
    assert broken(page) == []


def test_the_readme_is_a_front_page():
    lines = README.read_text(encoding="utf-8").count("\n")
    assert lines <= MAX_README_LINES, f"README.md has {lines} lines, at most {MAX_README_LINES}"


def test_every_docs_page_is_linked_from_the_readme_and_links_back():
    from_readme = {
        (README.parent / t.partition("#")[0]).resolve() for t in links(README) if local(t)
    }
    for page in sorted(DOCS.glob("*.md")):
        assert page.resolve() in from_readme, f"README.md does not link to docs/{page.name}"
        text = page.read_text(encoding="utf-8")
        assert text.startswith("# "), f"docs/{page.name}: no title"
        intro = split(text)[1][1]  # the paragraph after the title says what the page covers
        assert "../README.md" in LINK.findall(intro), f"docs/{page.name}: no link back to README"
