"""``approximator/act`` round trip against a bare zenoh-python get/reply, in the same run.

A short real run (``wolfpack up``, approximator included) leaves a fitted service behind
(kept in bench/out/runs and reused by the next invocation); then a client measures act
queries of one state and of a batch of 64, interleaved with a bare queryable in another
process (``--echo``) that answers every query with a fixed payload of the same size as the
service's reply, through the same router.  Two services answer: the run's own, whose answer
cache holds the states after the first query (``warm``: what a state asked again costs), and
a second one on a copy of the run started with ``--answer-cache 0`` (``cold``: every query
computed by the model), both asked through ``ApproximatorClient`` (encode, get, decode);
with ``--baseline CHECKOUT`` also that checkout's service on another copy, asked with a
plain get as before.  Ratios are service / bare, per round.

    python bench/approximator_act.py [--queries 300] [--rounds 3] [--baseline CHECKOUT]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402
from _machine import machine_info, machine_line  # noqa: E402

from bus.net import free_port, wait_for_port  # noqa: E402

RUN = "bench-act"
COLD = "bench-act-cold"
BASE = "bench-act-base"
RUNS = ROOT / "bench" / "out" / "runs"
CLI = [sys.executable, "-m", "deploy.cli", "--log-level", "WARNING"]
ONE = [[2, 1, 0, 7, 1, 0]]
BATCH = [[1 + i % 8, 1 + (i // 8) % 7, 0, 1 + (i * 3) % 8, 1 + i % 7, 0] for i in range(64)]
QUERIES = {"1 state": ONE, "64 states": BATCH}


def session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def echo(endpoint: str, sizes: str) -> None:
    """Bare queryables per size, replying with that many bytes: ``bench/echo/<size>`` with a
    default callback (a Python thread of its own), ``bench/echo/direct/<size>`` replying on
    zenoh's thread (``Callback(indirect=False)``) and dropping the query at once."""
    from zenoh.handlers import Callback

    with session(endpoint) as z:
        for size in map(int, sizes.split(",")):
            body = b"x" * size

            def direct(q, b=body):
                q.reply(q.key_expr, b)
                q.drop()

            z.declare_queryable(f"bench/echo/{size}", lambda q, b=body: q.reply(q.key_expr, b))
            z.declare_queryable(f"bench/echo/direct/{size}", Callback(direct, indirect=False))
        print("ready", flush=True)
        sys.stdin.read()


class Bench:
    """Router, the run's service (trained and fitted on first use) and a cold copy."""

    def __init__(self) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: list[subprocess.Popen] = []

    def start(self, *args: str, stdin=None, stdout=None, cwd=ROOT, env=None) -> subprocess.Popen:
        p = subprocess.Popen(args, cwd=cwd, stdin=stdin, stdout=stdout, text=True, env=env)
        self.procs.append(p)
        return p

    def service(self, run: str, *extra: str, checkout: Path = ROOT) -> None:
        common = ["--run", run, "--runs-dir", str(RUNS), "--connect", self.endpoint]
        env = {**os.environ, "PYTHONPATH": str(checkout)}
        self.start(*CLI, "approximator", *common, *extra, cwd=checkout, env=env)

    def __enter__(self) -> Bench:
        self.start(*CLI, "router", "--listen", self.endpoint)
        wait_for_port(self.port)
        self.service(RUN)
        fitted = RUNS / RUN / "approximator" / "models.json"
        if not fitted.exists():
            common = ["--run", RUN, "--runs-dir", str(RUNS), "--connect", self.endpoint]
            spec = ["--spec", "grid-paper-trace", "--episodes", "30"]
            kids = [subprocess.Popen([*CLI, "world", *spec, *common], cwd=ROOT)]
            kids += [
                subprocess.Popen([*CLI, "agent", "--id", str(i), *spec, *common], cwd=ROOT)
                for i in (0, 1)
            ]
            for k in kids:
                k.wait(300)
        return self

    def fit(self, z, baseline: Path | None = None) -> None:
        """Fit the kernel (once per run directory), then copy the run for the cold service
        (and for ``baseline``'s service)."""
        from approximator.client import ApproximatorClient
        from bus.keys import Keys

        api = ApproximatorClient(z, Keys(RUN))
        deadline = time.monotonic() + 30
        while True:
            try:
                records = json.loads((RUNS / RUN / "approximator" / "models.json").read_text())
            except (OSError, ValueError):
                records = {}
            if "kernel" in records:
                break
            try:
                api.fit(["kernel"], {"kernel": {"mode": "q", "bandwidth": 0.5}}, timeout=60)
            except Exception:  # the service may not be up yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        runs = [RUN, COLD]
        shutil.rmtree(RUNS / COLD, ignore_errors=True)
        shutil.copytree(RUNS / RUN / "approximator", RUNS / COLD / "approximator")
        self.service(COLD, "--answer-cache", "0")
        if baseline is not None:
            shutil.rmtree(RUNS / BASE, ignore_errors=True)
            shutil.copytree(RUNS / RUN / "approximator", RUNS / BASE / "approximator")
            self.service(BASE, checkout=baseline.resolve())
            runs.append(BASE)
        for run in runs:
            api = ApproximatorClient(z, Keys(run))
            for _ in range(100):
                try:
                    api.act(ONE, "kernel", timeout=1.0)
                    break
                except Exception:
                    time.sleep(0.2)

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            if p.stdin:
                p.stdin.close()
            p.terminate()
        for p in self.procs:
            p.wait(15)


def start_echo(bench: Bench, sizes) -> None:
    bare = bench.start(
        sys.executable, str(Path(__file__).resolve()), "--echo", bench.endpoint,
        ",".join(str(s) for s in sizes), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
    )  # fmt: skip
    assert bare.stdout.readline().strip() == "ready"
    time.sleep(0.5)


def timed(z, key: str, payload: bytes, n: int) -> list[float]:
    """``n`` plain gets (the defaults: consolidation auto, every reply collected)."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        replies = list(z.get(key, payload=payload, timeout=5.0))
        out.append(time.perf_counter() - t0)
        assert replies and replies[0].ok is not None, "no reply"
    return out


def timed_client(api, states, n: int, agent: int | None = None) -> list[float]:
    """``n`` asks through :class:`approximator.client.ApproximatorClient` (encode, get,
    decode)."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        api.act(states, "kernel", timeout=5.0, agent=agent)
        out.append(time.perf_counter() - t0)
    return out


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] * 1e6


def main(argv: list[str] | None = None) -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--echo":
        echo(sys.argv[2], sys.argv[3])
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--queries", type=int, default=300)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument(
        "--baseline", type=Path, help="also a service of this checkout (asked with a plain get)"
    )
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "approximator_act.json")
    args = p.parse_args(argv)
    m0 = machine_info()
    from approximator.client import ApproximatorClient
    from bus.approximation import ActRequest
    from bus.keys import Keys

    res = {}
    with Bench() as bench, session(bench.endpoint) as z:
        bench.fit(z, args.baseline)
        sizes = {}
        for name, states in QUERIES.items():
            req = ActRequest(tuple(map(tuple, states)), "kernel").encode()
            reply = next(iter(z.get(Keys(RUN).approximator_act, payload=req, timeout=5)))
            sizes[name] = (req, len(reply.ok.payload.to_bytes()))
        start_echo(bench, [s for _, s in sizes.values()])
        warm, cold = ApproximatorClient(z, Keys(RUN)), ApproximatorClient(z, Keys(COLD))
        for name, (req, size) in sizes.items():
            states = QUERIES[name]
            kinds = ("warm", "cold", "base") if args.baseline else ("warm", "cold")
            t = {k: [] for k in (*kinds, "bare")}
            ratios = {k: [] for k in kinds}
            for _ in range(args.rounds):
                got = {
                    "warm": timed_client(warm, states, args.queries),
                    "cold": timed_client(cold, states, args.queries),
                }
                if args.baseline:
                    got["base"] = timed(z, Keys(BASE).approximator_act, req, args.queries)
                got["bare"] = b = timed(z, f"bench/echo/{size}", req, args.queries)
                for k, v in got.items():
                    t[k] += v
                for k in kinds:
                    ratios[k].append(statistics.median(got[k]) / statistics.median(b))
            res[name] = {
                "reply_bytes": size,
                "request_bytes": len(req),
                **{f"{k}_p50_us": pct(v, 0.5) for k, v in t.items()},
                **{f"{k}_p99_us": pct(v, 0.99) for k, v in t.items()},
                **{f"{k}_ratio_per_round": [round(x, 2) for x in r] for k, r in ratios.items()},
                **{f"{k}_ratio": statistics.median(r) for k, r in ratios.items()},
            }
    m1 = machine_info()
    print(f"{machine_line(m0)}; end load {' '.join(f'{x:.2f}' for x in m1['loadavg'])}")
    print(
        "| query | request / reply bytes | service p50 (p99) | bare get/reply p50 (p99) "
        "| p50 ratio (per round) |"
    )
    print("|---|---:|---:|---:|---|")
    for name, r in res.items():
        whats = {"warm": "answer cache warm", "cold": "cold: the model computes",
                 "base": "before: the baseline's service, plain get"}  # fmt: skip
        for k, what in whats.items():
            if f"{k}_ratio" not in r:
                continue
            print(
                f"| {name}, {what} | {r['request_bytes']} / {r['reply_bytes']} | "
                f"{r[f'{k}_p50_us']:,.0f} us ({r[f'{k}_p99_us']:,.0f}) | "
                f"{r['bare_p50_us']:,.0f} us ({r['bare_p99_us']:,.0f}) | "
                f"**{r[f'{k}_ratio']:.2f}** ({', '.join(map(str, r[f'{k}_ratio_per_round']))}) |"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"machine": m0, "end_load": m1["loadavg"], **res}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
