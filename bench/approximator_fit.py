"""Speed and memory of the approximators' core, as ratios measured in one run.

* Kernel predict (eq. 18), 1,000 queries x 50,000 samples x 16 dims: ``NadarayaWatson``
  (chunked) against a dense numpy reference of the same maths (one matrix product plus exp,
  the whole 1,000 x 50,000 matrix at once), each in a fresh process so its peak RSS is its
  own; the answers are compared.
* Kernel predict against statsmodels' ``KernelReg`` (local constant, Gaussian, the same
  fixed bandwidth) on a size statsmodels finishes in well under a minute.
* MLP fits (both modes) on the grid data of a real first phase: seconds and epochs.

Run from the project root::

    python bench/approximator_fit.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from _machine import machine_info, machine_line  # noqa: E402

SIGMA = 2.0


def _data(n: int, m: int, d: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    Y = np.sin(X[:, :3]).astype(np.float64)
    Xq = rng.normal(size=(m, d))
    return X, Y, Xq


def _peak_rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def dense(X, Y, Xq, sigma):
    d2 = (Xq**2).sum(1)[:, None] + (X**2).sum(1)[None, :] - 2 * Xq @ X.T
    w = np.exp(-np.maximum(d2, 0) / (2 * sigma**2))
    return (w @ Y) / w.sum(1, keepdims=True)


def child(which: str, n: int, m: int, d: int) -> None:
    """One measurement in this (fresh) process; prints JSON."""
    X, Y, Xq = _data(n, m, d)
    base = _peak_rss_mib()
    if which == "ours":
        from approximator.kernel import NadarayaWatson

        nw = NadarayaWatson(SIGMA).fit(X, Y)
        t0 = time.perf_counter()
        out = nw.predict(Xq)
    else:
        t0 = time.perf_counter()
        out = dense(X, Y, Xq, SIGMA)
    seconds = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "seconds": seconds,
                "peak_mib": _peak_rss_mib(),
                "over_data_mib": _peak_rss_mib() - base,
                "checksum": float(np.nansum(out)),
                "out": out[:5].tolist(),
            }
        )
    )


def run_child(which: str, n: int, m: int, d: int) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--child", which, str(n), str(m), str(d)],
        capture_output=True, text=True, check=True, cwd=ROOT,
    )  # fmt: skip
    return json.loads(out.stdout)


def bench_dense(repeats: int, n: int, m: int, d: int) -> dict:
    rows = {"ours": [], "dense": []}
    for _ in range(repeats):  # interleaved, so both see the same machine load
        for which in rows:
            rows[which].append(run_child(which, n, m, d))
    ours, ref = rows["ours"][0]["out"], rows["dense"][0]["out"]
    agree = float(np.max(np.abs(np.array(ours) - np.array(ref))))
    ratios = [r["seconds"] / o["seconds"] for o, r in zip(rows["ours"], rows["dense"], strict=True)]
    return {
        "size": [m, n, d],
        "ours_seconds": statistics.median(r["seconds"] for r in rows["ours"]),
        "dense_seconds": statistics.median(r["seconds"] for r in rows["dense"]),
        "speedup_per_round": [round(x, 2) for x in ratios],
        "speedup": statistics.median(ratios),
        "ours_peak_mib": max(r["peak_mib"] for r in rows["ours"]),
        "dense_peak_mib": max(r["peak_mib"] for r in rows["dense"]),
        "ours_over_data_mib": max(r["over_data_mib"] for r in rows["ours"]),
        "dense_over_data_mib": max(r["over_data_mib"] for r in rows["dense"]),
        "max_abs_difference": agree,
    }


def bench_statsmodels(repeats: int, n: int, m: int, d: int) -> dict:
    from statsmodels.nonparametric.kernel_regression import KernelReg

    from approximator.kernel import NadarayaWatson

    X, Y, Xq = _data(n, m, d, seed=1)
    y = Y[:, 0]
    ours_t, sm_t = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        ours = NadarayaWatson(SIGMA).fit(X, y[:, None]).predict(Xq)[:, 0]
        ours_t.append(time.perf_counter() - t0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            kr = KernelReg(y, X, var_type="c" * d, reg_type="lc", bw=[SIGMA] * d)
            theirs = kr.fit(Xq)[0]
            sm_t.append(time.perf_counter() - t0)
    ratios = [s / o for o, s in zip(ours_t, sm_t, strict=True)]
    return {
        "size": [m, n, d],
        "ours_seconds": statistics.median(ours_t),
        "statsmodels_seconds": statistics.median(sm_t),
        "speedup": statistics.median(ratios),
        "speedup_per_round": [round(x) for x in ratios],
        "max_abs_difference": float(np.max(np.abs(ours - theirs))),
    }


def bench_mlp(seed: int) -> dict:
    from approximator.data import from_snapshots, informed
    from approximator.mlp import MLPApproximator
    from deploy.local import train_local
    from deploy.spec import load_spec

    spec = load_spec(ROOT / "deploy" / "specs" / "grid-paper-trace.toml")
    spec = spec.with_overrides(seed=seed, episodes=150, name="bench")
    run = train_local(spec)
    env = spec.world.build(spec.world_seed())
    data = from_snapshots({r.agent_id: r.snapshot() for r in run.robots}, env.observation_space)
    out = {"samples": data.n_samples}
    for name, d, opts in (
        ("ours", informed(data), {"mode": "ours"}),
        ("ours, all samples", data, {"mode": "ours"}),
        ("paper", data, {"mode": "paper"}),
    ):
        m = MLPApproximator(**opts)
        rep = m.fit(d, env.observation_space)
        out[name] = {
            "seconds": round(rep.seconds, 2),
            "epochs": rep.extra["epochs"],
            "accuracy": round(rep.accuracy, 3),
            "samples": int(d.visited.any(axis=1).sum()),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2], *map(int, sys.argv[3:6]))
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "approximator_fit.json")
    args = p.parse_args(argv)
    m0 = machine_info()
    t0 = time.perf_counter()
    res = {
        "dense": bench_dense(args.repeats, 50_000, 1_000, 16),
        "statsmodels": bench_statsmodels(args.repeats, 10_000, 500, 16),
        "statsmodels_small": bench_statsmodels(args.repeats, 2_000, 200, 16),
        "mlp": bench_mlp(0),
    }
    res["machine"] = machine_info()
    print(
        f"{time.perf_counter() - t0:.0f} s; start {machine_line(m0)}; end load {res['machine']['loadavg']}"  # noqa: E501
    )
    dn, sm = res["dense"], res["statsmodels"]
    print(
        "| kernel predict | queries x samples x dims | seconds | vs ours | peak RSS | over the data |"  # noqa: E501
    )
    print("|---|---|---:|---:|---:|---:|")
    size = " x ".join(f"{v:,}" for v in dn["size"])
    print(
        f"| ours (chunked) | {size} | {dn['ours_seconds']:.2f} | 1.00 | {dn['ours_peak_mib']:.0f} MiB | {dn['ours_over_data_mib']:.0f} MiB |"  # noqa: E501
    )
    print(
        f"| dense numpy reference | {size} | {dn['dense_seconds']:.2f} | {1 / dn['speedup']:.2f} (rounds {dn['speedup_per_round']}) | {dn['dense_peak_mib']:.0f} MiB | {dn['dense_over_data_mib']:.0f} MiB |"  # noqa: E501
    )
    for sm in (res["statsmodels"], res["statsmodels_small"]):
        size = " x ".join(f"{v:,}" for v in sm["size"])
        print(f"| ours | {size} | {sm['ours_seconds']:.4f} | 1 | | |")
        print(
            f"| statsmodels KernelReg | {size} | {sm['statsmodels_seconds']:.2f} | {sm['speedup']:.0f}x slower (rounds {sm['speedup_per_round']}) | | |"  # noqa: E501
        )
    print(
        f"answers agree: dense {dn['max_abs_difference']:.1e}, statsmodels {sm['max_abs_difference']:.1e}"  # noqa: E501
    )
    print(f"MLP fits on {res['mlp']['samples']} grid samples:")
    for k, v in res["mlp"].items():
        if isinstance(v, dict):
            print(
                f"  {k:18s} {v['seconds']:6.2f} s  {v['epochs']:4d} epochs  training accuracy {v['accuracy']:.3f}  ({v['samples']} samples)"  # noqa: E501
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    return 0  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
