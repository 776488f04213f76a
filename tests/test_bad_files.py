"""Malformed files a user hands us: one clear error naming the file and the field, exit
code 2, never a traceback; a reader that goes away ends a command quietly."""

from __future__ import annotations

import subprocess
import zlib

import msgpack
import pytest

from deploy.cli import main
from learner.snapshot import SnapshotError
from learner.wolf_phc import WoLFPHC, WoLFPHCConfig
from storage.rundir import RunDir

from conftest import PAPER, child_env, wolfpack_argv


def error_of(capsys, *argv: str) -> str:
    code = main(list(argv))
    out = capsys.readouterr()
    assert code == 2, out
    assert "Traceback" not in out.err
    lines = [line for line in out.err.splitlines() if line.startswith("wolfpack: error:")]
    assert len(lines) == 1, out.err
    return lines[0]


SPECS = {
    "bad-type": ('[run]\nname = "x"\nepisodes = "ten"\n', ["run.episodes", "'ten'"]),
    "bad-range": ("[learner]\nalpha = 1.5\n", ["alpha", "1.5"]),
    "unknown-key": ("[learner]\nalhpa = 0.1\n", ["alhpa", "[learner]"]),
    "unknown-table": ("[lerner]\nalpha = 0.1\n", ["lerner"]),
    "bad-toml": ("[run\n", ["not valid TOML", "line 1"]),
    "layout-field": ('[world]\nlayout = "LAYOUT"\n', ["world.layout", "starts[1]"]),
    "layout-missing": ('[world]\nlayout = "nowhere.toml"\n', ["world.layout", "not found"]),
}


@pytest.mark.parametrize("case", sorted(SPECS))
def test_a_malformed_spec_names_the_file_and_the_field(tmp_path, capsys, case):
    text, wanted = SPECS[case]
    layout = tmp_path / "layout.toml"
    layout.write_text('target = [3, 4]\nstarts = [[2, 1], [7, "x"]]\n')
    spec = tmp_path / f"{case}.toml"
    spec.write_text(text.replace("LAYOUT", str(layout)))
    err = error_of(capsys, "train", "--local", "--spec", str(spec), "--runs-dir", str(tmp_path))
    assert str(spec) in err, err
    for w in wanted:
        assert w in err, err


LAYOUTS = {
    "cell": ("target = [3, 4]\nstarts = [[2, 1], [7]]\n", "starts[1]"),
    "type": ('width = "8"\ntarget = [3, 4]\nstarts = [[2, 1]]\n', "width"),
    "missing": ("starts = [[2, 1]]\n", "'target'"),
    "unknown": ("target = [3, 4]\nstarts = [[2, 1]]\ntargte = 1\n", "targte"),
    "outside": ("target = [30, 4]\nstarts = [[2, 1]]\n", "(30, 4) outside the grid"),
}


@pytest.mark.parametrize("case", sorted(LAYOUTS))
def test_a_malformed_layout_names_the_file_and_the_field(tmp_path, capsys, case):
    text, field = LAYOUTS[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    err = error_of(capsys, "layout", str(path))
    assert str(path) in err and field in err, err


ZENOH = {
    "type": ("{ mode: 5 }", ["expected either 'router', 'peer' or 'client'", "line 1"]),
    "unknown": ('{ mdoe: "peer" }', ["unknown field `mdoe`", "line 1"]),
    "number": ('{\n  transport: { link: { tx: { lease: "long" } } },\n}', ["line 2", "lease"]),
    "syntax": ('{ mode: "peer", connect: { endpoints: ', ["1:"]),
}


@pytest.mark.parametrize("case", sorted(ZENOH))
def test_a_malformed_zenoh_config_names_the_file_and_the_field(tmp_path, capsys, case):
    text, wanted = ZENOH[case]
    path = tmp_path / f"{case}.json5"
    path.write_text(text)
    err = error_of(capsys, "router", "--zenoh-config", str(path))
    assert f"Zenoh config {path}" in err, err
    assert ".rs:" not in err and "Some(Location" not in err, err
    for w in wanted:
        assert w in err, err


def test_a_damaged_snapshot_file_names_the_file_and_the_field(tmp_path):
    run = RunDir(tmp_path / "r")
    learner = WoLFPHC.from_config(5, WoLFPHCConfig(), seed=0)
    for s in range(3):
        learner.update(s, 1, 1.0, s + 1, False)
    good = learner.to_snapshot()
    outer = msgpack.unpackb(good)
    body = msgpack.unpackb(outer["body"])
    body["q"] = body["q"][:-8]  # one float short
    raw = msgpack.packb(body, use_bin_type=True)
    short_q = msgpack.packb({**outer, "body": raw, "crc32": zlib.crc32(raw)}, use_bin_type=True)
    cases = {
        "truncated": (good[: len(good) // 2], "truncated"),
        "bit flip": (good[:-3] + bytes([good[-3] ^ 1]) + good[-2:], "CRC-32"),
        "field": (short_q, "'q'"),
        "not a snapshot": (msgpack.packb({"format": "x"}), "format 'x'"),
    }
    for name, (data, field) in cases.items():
        run.write_snapshot(0, data)
        with pytest.raises(SnapshotError) as exc:
            run.read_snapshot(0)
        msg = str(exc.value)
        assert str(run.snapshot_path(0)) in msg and field in msg, (name, msg)
    run.write_snapshot(0, good)
    assert run.read_snapshot(0) == good


def test_a_reader_that_goes_away_ends_a_command_quietly(tmp_path):
    """`wolfpack layout paper | head -3`: the reader closed the pipe before the output."""
    p = subprocess.Popen(
        wolfpack_argv("layout", "paper"), cwd=tmp_path, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, env=child_env(),
    )  # fmt: skip
    p.stdout.close()  # before the interpreter has even started: every write fails
    err = p.stderr.read().decode()
    assert p.wait(30) == 141, err  # 128 + SIGPIPE, as cat or yes would
    assert err == "", err
    r = subprocess.run(
        f"{' '.join(wolfpack_argv('layout', 'paper'))} | head -3", shell=True, cwd=tmp_path,
        capture_output=True, text=True, env=child_env(), timeout=30,
    )  # fmt: skip
    assert r.stderr == "" and len(r.stdout.splitlines()) == 3, r


CHECKPOINTS = {
    "not-json": ("{", ["not JSON"]),
    "format": ('{"format": "x", "version": 1, "checkpoints": []}', ["format"]),
    "field": (
        '{"format": "wolfpack.world-checkpoints", "version": 1,'
        ' "checkpoints": [{"episode": 10, "tick": -4}]}',
        ["checkpoints[0].tick", "-4"],
    ),
}


@pytest.mark.parametrize("case", sorted(CHECKPOINTS))
def test_a_damaged_checkpoint_file_names_the_file_and_the_field(tmp_path, capsys, case):
    text, wanted = CHECKPOINTS[case]
    run = RunDir(tmp_path / "r")
    run.write_spec(PAPER.read_text().replace('name = "grid-paper"', 'name = "r"'))
    run.checkpoints_path.write_text(text)
    err = error_of(capsys, "up", "--resume", str(run.path), "--no-progress")
    assert str(run.checkpoints_path) in err, err
    for w in wanted:
        assert w in err, err


def test_a_damaged_checkpoint_snapshot_stops_a_resume_before_it_starts(tmp_path, capsys):
    run = RunDir(tmp_path / "r")
    run.write_spec(PAPER.read_text().replace('name = "grid-paper"', 'name = "r"'))
    run.write_checkpoint(10, 4001)
    run.write_snapshot(0, b"\x93garbage", 10)
    err = error_of(capsys, "up", "--resume", str(run.path), "--no-progress")
    assert str(run.snapshot_path(0, 10)) in err, err
