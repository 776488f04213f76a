"""``approximator/act`` round trip against a bare zenoh-python get/reply, in the same run.

A short real run (``wolfpack up``, approximator included) leaves a fitted service behind;
then a client measures act queries of one state and of a batch of 64, interleaved with a
bare queryable in another process (``--echo``) that answers every query with a fixed
payload of the same size as the service's reply, through the same router.  Ratios are
service / bare, per round.

    python bench/approximator_act.py [--queries 300] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402
from _machine import machine_info, machine_line  # noqa: E402

from bus.net import free_port  # noqa: E402

RUN = "bench-act"


def _session(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def echo(endpoint: str, sizes: str) -> None:
    """A bare queryable per size: replies with that many bytes."""
    with _session(endpoint) as z:
        for size in map(int, sizes.split(",")):
            body = b"x" * size
            z.declare_queryable(f"bench/echo/{size}", lambda q, b=body: q.reply(q.key_expr, b))
        print("ready", flush=True)
        sys.stdin.read()


def timed(z, key: str, payload: bytes, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        replies = list(z.get(key, payload=payload, timeout=5.0))
        out.append(time.perf_counter() - t0)
        assert replies and replies[0].ok is not None, "no reply"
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
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "approximator_act.json")
    args = p.parse_args(argv)
    m0 = machine_info()
    runs = ROOT / "bench" / "out" / "runs"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cli = [sys.executable, "-m", "deploy.cli", "--log-level", "WARNING"]
    router = subprocess.Popen([*cli, "router", "--listen", endpoint], cwd=ROOT)
    time.sleep(1.5)
    service = subprocess.Popen(
        [*cli, "approximator", "--run", RUN, "--runs-dir", str(runs), "--connect", endpoint],
        cwd=ROOT,
    )
    procs = [router, service]
    try:
        common = ["--run", RUN, "--runs-dir", str(runs), "--connect", endpoint]
        spec = ["--spec", "grid-paper-trace", "--episodes", "30"]
        kids = [subprocess.Popen([*cli, "world", *spec, *common], cwd=ROOT)]
        kids += [
            subprocess.Popen([*cli, "agent", "--id", str(i), *spec, *common], cwd=ROOT)
            for i in (0, 1)
        ]
        for k in kids:
            k.wait(300)
        with _session(endpoint) as z:
            from approximator.client import ApproximatorClient
            from bus.approximation import ActRequest
            from bus.keys import Keys

            api = ApproximatorClient(z, Keys(RUN))
            api.fit(["kernel"], {"kernel": {"mode": "q", "bandwidth": 0.5}})
            one = [[2, 1, 0, 7, 1, 0]]
            batch = [
                [1 + i % 8, 1 + (i // 8) % 7, 0, 1 + (i * 3) % 8, 1 + i % 7, 0] for i in range(64)
            ]
            sizes = {}
            for name, states in (("1 state", one), ("64 states", batch)):
                req = ActRequest(tuple(map(tuple, states)), "kernel").encode()
                reply = next(iter(z.get(Keys(RUN).approximator_act, payload=req, timeout=5)))
                sizes[name] = (req, len(reply.ok.payload.to_bytes()))
            bare = subprocess.Popen(
                [sys.executable, __file__, "--echo", endpoint,
                 ",".join(str(s) for _, s in sizes.values())],
                cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
            procs.append(bare)
            assert bare.stdout.readline().strip() == "ready"
            time.sleep(0.5)
            res = {}
            for name, (req, size) in sizes.items():
                real, base, ratios = [], [], []
                for _ in range(args.rounds):
                    r = timed(z, Keys(RUN).approximator_act, req, args.queries)
                    b = timed(z, f"bench/echo/{size}", req, args.queries)
                    real += r
                    base += b
                    ratios.append(statistics.median(r) / statistics.median(b))
                res[name] = {
                    "reply_bytes": size,
                    "request_bytes": len(req),
                    "service_p50_us": pct(real, 0.5),
                    "service_p99_us": pct(real, 0.99),
                    "bare_p50_us": pct(base, 0.5),
                    "bare_p99_us": pct(base, 0.99),
                    "p50_ratio_per_round": [round(x, 2) for x in ratios],
                    "p50_ratio": statistics.median(ratios),
                }
    finally:
        for p_ in procs:
            if p_.stdin:
                p_.stdin.close()
            p_.terminate()
        for p_ in procs:
            p_.wait(15)
    print(f"{machine_line(m0)}; end load {machine_info()['loadavg']}")
    print(
        "| query | request / reply bytes | service p50 | p99 | bare get/reply p50 | p99 "
        "| p50 ratio (per round) |"
    )
    print("|---|---:|---:|---:|---:|---:|---|")
    for name, r in res.items():
        print(
            f"| {name} | {r['request_bytes']} / {r['reply_bytes']} | "
            f"{r['service_p50_us']:.0f} us | {r['service_p99_us']:.0f} us | "
            f"{r['bare_p50_us']:.0f} us | {r['bare_p99_us']:.0f} us | "
            f"**{r['p50_ratio']:.2f}** ({', '.join(map(str, r['p50_ratio_per_round']))}) |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
