"""docs/commands.md against the parser: every command and every option the parser has is in
the page (each command's own options in its section, the shared Zenoh session options in
theirs), every option the page names exists where it is named, and every option has help
text.  Plus the small command-line promises of that page."""

from __future__ import annotations

import argparse
import re

import pytest

from deploy.cli import build_parser, main, values_of

from conftest import ROOT

PAGE = ROOT / "docs" / "commands.md"
OPTION = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
SECTION = re.compile(r"^### (.+)$", re.MULTILINE)
SESSION = "Zenoh session options"


def commands(parser: argparse.ArgumentParser | None = None) -> dict[str, argparse.ArgumentParser]:
    """Every command by its words (``ros2 sim`` for a subcommand), its group too (``ros2``)."""
    parser = parser or build_parser()
    sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
    out = {}
    for name, p in sub.choices.items() if sub is not None else ():
        out[name] = p
        out |= {f"{name} {inner}": q for inner, q in commands(p).items()}
    return out


def options(p: argparse.ArgumentParser, *, session: bool | None = None) -> set[str]:
    """``p``'s long options (not --help): all, only the session group's, or all but them."""
    group = next((g for g in p._action_groups if g.title == "Zenoh session"), None)
    theirs = set(group._group_actions) if group is not None else set()
    out = set()
    for a in p._actions:
        if "--help" in a.option_strings or (session is not None and (a in theirs) != session):
            continue
        out |= {o for o in a.option_strings if o.startswith("--")}
    return out


def sections() -> dict[str, str]:
    """The page's command sections: ``wolfpack X`` -> its text (``wolfpack`` the global one)."""
    text = PAGE.read_text()
    marks = list(SECTION.finditer(text))
    out = {}
    for m, nxt in zip(marks, [*marks[1:], None], strict=True):
        body = text[m.end() : nxt.start() if nxt else text.find("\n## ", m.end())]
        out[m.group(1).strip("`")] = body
    return out


def test_every_command_and_option_of_the_parser_is_in_the_page_and_no_other():
    page, cmds = sections(), commands()
    assert set(page) == {"wolfpack", SESSION} | {f"wolfpack {c}" for c in cmds}, sorted(page)
    top = {o for a in build_parser()._actions for o in a.option_strings if o.startswith("--")}
    assert set(OPTION.findall(page["wolfpack"])) == top
    session_options = None
    for name, p in cmds.items():
        named = set(OPTION.findall(page[f"wolfpack {name}"]))
        assert named <= options(p), f"{name}: the page names {sorted(named - options(p))}"
        own = options(p, session=False)
        assert own <= named, f"wolfpack {name}: {sorted(own - named)} missing from the page"
        shared = options(p, session=True)
        link = f"[{SESSION}](#zenoh-session-options)" in page[f"wolfpack {name}"]
        assert link == bool(shared), f"wolfpack {name}: a link to the {SESSION} iff it takes them"
        if shared:
            assert session_options in (None, shared)
            session_options = shared
    assert set(OPTION.findall(page[SESSION])) == session_options
    takers = {c for c, p in cmds.items() if options(p, session=True)}
    listed = set(re.findall(r"`(\w+(?: \w+)?)`", page[SESSION].split(" take ")[0]))
    assert listed == takers, (listed, takers)


def test_every_option_of_every_command_has_help_text():
    missing = [
        f"wolfpack {name} {'/'.join(a.option_strings)}"
        for name, p in commands().items()
        for a in p._actions
        if a.option_strings and not a.help
    ]
    assert not missing, missing


def test_version_and_value_flags(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert re.match(r"wolfpack \S+", capsys.readouterr().out)
    assert values_of(["query", "--state", "-1,1,0", "--run", "r"]) == [
        "query", "--state=-1,1,0", "--run", "r"
    ]  # fmt: skip
    args = build_parser().parse_args(values_of(["query", "--run", "r", "--state", "-1,1,0,6,1,0"]))
    assert args.state == ["-1,1,0,6,1,0"]


@pytest.mark.parametrize(
    ("argv", "wanted"),
    [
        (["eval", "--run", "r", "--count", "-3"], "argument --count: must be >= 1, got -3"),
        (["certs", "--run", "r", "--out", "x", "--agents", "0"], "--agents: must be >= 1, got 0"),
        (["train", "--local", "--episodes", "0"], "--episodes: must be >= 1, got 0"),
        (["agent", "--id", "-1", "--run", "r"], "--id: must be >= 0, got -1"),
    ],
)
def test_out_of_range_options_are_usage_errors(capsys, argv, wanted):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert wanted in capsys.readouterr().err
