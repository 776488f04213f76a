"""The wheel a user installs: built from a copy of the tree, installed into a fresh
environment, run from another directory with a built-in spec."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig

from storage.rundir import RunDir

from conftest import ROOT

SKIP = shutil.ignore_patterns(".venv", ".git", "runs", "build", "*.egg-info", "__pycache__",
                              ".*_cache", ".hypothesis", "bench")  # fmt: skip


def test_the_wheel_installs_and_runs_a_builtin_spec_from_another_directory(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=SKIP)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
         "--no-index", str(src), "-w", str(tmp_path / "dist")],
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    out = build.stdout + build.stderr
    assert build.returncode == 0, out
    assert "absent from the `packages` configuration" not in out, out
    (wheel,) = (tmp_path / "dist").glob("wolfpack-*.whl")

    # A fresh environment: the wheel's own packages, and this environment's third-party
    # packages through a .pth line (a .pth found that way is not run, so this environment's
    # editable install of the source tree stays out of sight).
    env_dir = tmp_path / "fresh"
    subprocess.run([sys._base_executable, "-m", "venv", "--without-pip", str(env_dir)],
                   check=True, timeout=60)  # fmt: skip
    py = env_dir / "bin" / "python"
    site = subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (env_dir / site.removeprefix(str(env_dir) + "/")).joinpath("deps.pth").write_text(
        "\n".join(sorted(deps)) + "\n"
    )
    r = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index",
         "--quiet", str(wheel)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run(
        [py, "-c", "import deploy, world; from importlib import resources as r; "
         "print(deploy.__file__); print((r.files('deploy') / 'zenoh' / 'router.json5').is_file())"],
        cwd=elsewhere, capture_output=True, text=True, env=env, timeout=60,
    )  # fmt: skip
    assert where.returncode == 0, where.stderr
    assert where.stdout.split() == [f"{site}/deploy/__init__.py", "True"], where.stdout
    wolfpack = env_dir / "bin" / "wolfpack"
    r = subprocess.run(
        [wolfpack, "train", "--local", "--spec", "grid-paper", "--episodes", "3", "--run", "w",
         "--no-progress"],
        cwd=elsewhere, capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "run w" in r.stdout
    assert len(RunDir(elsewhere / "runs" / "w").read_episodes()) == 3
    r = subprocess.run([wolfpack, "layout", "paper"], cwd=elsewhere, capture_output=True,
                       text=True, env=env, timeout=60)  # fmt: skip
    assert r.returncode == 0 and "exact optimum" in r.stdout, r.stderr
    # a command of a package above deploy reaches the CLI through the wheel's entry points
    r = subprocess.run([wolfpack, "study", "--help"], cwd=elsewhere, capture_output=True,
                       text=True, env=env, timeout=60)  # fmt: skip
    assert r.returncode == 0 and "--resume" in r.stdout, r.stdout + r.stderr
