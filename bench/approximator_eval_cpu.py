"""The approximator service's CPU per evaluation tick, this checkout against another.

Each round runs ``wolfpack up --spec grid-paper-trace --episodes 30 --seed 3 --evaluate
bottom-row`` (the approximator's timeout raised to 5 s, as the evaluation test does, so a
loaded machine does not turn answers into fallbacks) once with this checkout and once with
``--baseline CHECKOUT`` (interleaved, the same command, the same venv; the checkout's
modules first on the path).  A monitor session on the run's router watches
``agent/0/obs`` for the first evaluation tick and the first tick of the kernel pass, and
``world/evaluation`` for the end; the service process's CPU time (user + system, from
/proc via psutil) is read at the first evaluation tick (its fits are done by then) and at
the end.  The qtable pass asks nothing, so the CPU is divided by the ticks of the kernel
and MLP passes, in which every agent asks for its unknown states once a tick.  The
evaluation's figures (``eval-bottom-row.json``) of both checkouts are compared too.

    python bench/approximator_eval_cpu.py --baseline /tmp/approx-base [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import msgpack  # noqa: E402
import psutil  # noqa: E402
import zenoh  # noqa: E402
from _machine import machine_info, machine_line  # noqa: E402

from bus.net import free_port  # noqa: E402


def service_cpu(proc: psutil.Process) -> float:
    t = proc.cpu_times()
    return t.user + t.system


def find_service(up: psutil.Process, run: str, timeout: float = 60.0) -> psutil.Process:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for c in up.children(recursive=True):
            try:
                cmd = c.cmdline()
            except psutil.Error:
                continue
            if "approximator" in cmd and run in cmd:
                return c
        time.sleep(0.05)
    raise RuntimeError("no approximator process")


class Monitor:
    def __init__(self, z: zenoh.Session, root: str, service: psutil.Process) -> None:
        self.service = service
        self.first_tick = self.kernel_tick = None
        self.cpu_first = self.cpu_end = None
        self.ticks = None
        self.done = threading.Event()
        self.kernel_seen = threading.Event()
        self.obs = z.declare_subscriber(f"{root}/agent/0/obs", self._on_obs)
        self.end = z.declare_subscriber(f"{root}/world/evaluation", self._on_end)

    def _on_obs(self, sample) -> None:
        if self.kernel_tick is not None:
            return
        body = msgpack.unpackb(sample.payload.to_bytes())
        method = body.get("method")
        if method is None:
            return
        if self.first_tick is None:
            self.cpu_first = service_cpu(self.service)
            self.first_tick = body["tick"]
        if method != "qtable":
            self.kernel_tick = body["tick"]
            self.kernel_seen.set()

    def _on_end(self, sample) -> None:
        self.cpu_end = service_cpu(self.service)
        self.ticks = msgpack.unpackb(sample.payload.to_bytes())["ticks"]
        self.done.set()


def spec_file(runs: Path, timeout: float) -> Path:
    """grid-paper-trace with the approximator's timeout raised: on a loaded machine a query
    of 0.1 s times out now and then, and a fallback to the table changes the figures."""
    text = (ROOT / "deploy" / "specs" / "grid-paper-trace.toml").read_text()
    assert "timeout = 0.1 " in text
    p = runs / "spec.toml"
    p.write_text(text.replace("timeout = 0.1 ", f"timeout = {timeout} ", 1))
    return p


def one_run(checkout: Path, runs: Path, name: str, spec: Path) -> dict:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    argv = [sys.executable, "-m", "deploy.cli", "--log-level", "WARNING", "up", "--run", name,
            "--runs-dir", str(runs), "--listen", endpoint, "--no-progress",
            "--spec", str(spec), "--episodes", "30", "--seed", "3",
            "--evaluate", "bottom-row"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    log = open(runs / f"{name}.log", "w")  # noqa: SIM115
    up = subprocess.Popen(argv, cwd=checkout, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        service = find_service(psutil.Process(up.pid), name)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        deadline = time.monotonic() + 30
        while True:
            try:
                z = zenoh.open(conf)
                break
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        with z:
            mon = Monitor(z, f"wolfpack/{name}", service)
            if mon.kernel_seen.wait(600):
                mon.obs.undeclare()  # decode nothing more
            assert mon.done.wait(900), "the evaluation did not end"
        assert up.wait(120) == 0, (runs / f"{name}.log").read_text()[-3000:]
    finally:
        if up.poll() is None:
            up.terminate()
            up.wait(30)
        log.close()
    run_dir = runs / name
    ev = json.loads((run_dir / "eval-bottom-row.json").read_text())
    stats = json.loads((run_dir / "approximator-0.stats.json").read_text())
    asking = mon.first_tick + mon.ticks - mon.kernel_tick
    cpu = mon.cpu_end - mon.cpu_first
    fallbacks = {m["method"]: m["fallback_failures"] for m in ev["methods"]}
    return {
        "fallbacks": fallbacks,
        "cpu_s": cpu,
        "ticks": mon.ticks,
        "asking_ticks": asking,
        "cpu_per_tick_us": cpu / asking * 1e6,
        "act_queries": stats["act_queries"],
        "states_answered": stats["states_answered"],
        "cache": stats.get("cache"),
        "methods": ev["methods"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", type=Path, required=True, help="a checkout to compare with")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--timeout", type=float, default=5.0, help="[approximator] timeout (s)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "approximator_eval.json")
    args = p.parse_args(argv)
    m0 = machine_info()
    res: dict[str, list[dict]] = {"baseline": [], "this": []}
    loads = []
    with tempfile.TemporaryDirectory(prefix="evalcpu-") as tmp:
        runs = Path(tmp)
        spec = spec_file(runs, args.timeout)
        for r in range(args.rounds):
            for which, checkout in (("baseline", args.baseline.resolve()), ("this", ROOT)):
                loads.append(os.getloadavg()[0])
                res[which].append(one_run(checkout, runs, f"cpu-{which}-{r}", spec))
                x = res[which][-1]
                print(f"round {r} {which}: {x['cpu_s']:.2f} s CPU over {x['asking_ticks']} "
                      f"asking ticks = {x['cpu_per_tick_us']:.0f} us a tick; "
                      f"{x['act_queries']} queries, cache {x['cache']}, "
                      f"fallbacks {x['fallbacks']}", flush=True)  # fmt: skip
    m1 = machine_info()
    same = all(x["methods"] == res["baseline"][0]["methods"] for v in res.values() for x in v)
    base = [x["cpu_per_tick_us"] for x in res["baseline"]]
    this = [x["cpu_per_tick_us"] for x in res["this"]]
    ratios = [t / b for t, b in zip(this, base, strict=True)]
    print(f"{machine_line(m0)}; load at each run's start {[round(x, 1) for x in loads]}; "
          f"end load {' '.join(f'{x:.2f}' for x in m1['loadavg'])}")  # fmt: skip
    print("| service | CPU per asking tick (median) | per round | act queries | states answered "
          "| computed by the model |")  # fmt: skip
    print("|---|---:|---|---:|---:|---:|")
    for which, v in (("before (baseline)", res["baseline"]), ("after (this)", res["this"])):
        c = v[0]["cache"]
        computed = f"{c['misses']:,}" if c else f"{v[0]['states_answered']:,} (all)"
        per = ", ".join(f"{x['cpu_per_tick_us']:,.0f}" for x in v)
        med = statistics.median(x["cpu_per_tick_us"] for x in v)
        print(f"| {which} | {med:,.0f} us | {per} | {v[0]['act_queries']:,} | "
              f"{v[0]['states_answered']:,} | {computed} |")  # fmt: skip
    print(f"after / before: **{statistics.median(ratios):.3f}** (per round "
          f"{', '.join(f'{x:.3f}' for x in ratios)}); figures identical: {same}")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    out = {"machine": m0, "loads": loads, "end_load": m1["loadavg"], "same_figures": same,
           "ratios": ratios, **res}  # fmt: skip
    args.out.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
