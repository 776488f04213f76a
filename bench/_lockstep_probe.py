"""Bare zenoh-python lockstep probe: the processes ``bench/lockstep_bus.py`` starts.

The same topology as ``wolfpack up`` (a router process, world and agents as peers connected
to it, multicast scouting off) and the same callback style as ``world/server.py`` and
``agents/process.py`` (default Python callbacks; the world's act callback that completes a
tick publishes the next one, its main thread only resends; the reply put from inside the
agent's callback; publishers with ``BLOCK`` and ``express=True``),
but no learning, no environment and no msgpack: payloads are raw bytes of the sizes the
bench computes from our encoded messages.  Layout of the payloads (little-endian)::

    obs    tick (8 bytes) + zero padding            world -> agent <i>, BLOCK, express
    state  tick (8 bytes) + zero padding            world -> world/state, DROP
    act    tick (8 bytes) + agent id (4) + padding  agent <i> -> world, BLOCK, express

Roles, one per process::

    python bench/_lockstep_probe.py router --listen tcp/127.0.0.1:PORT
    python bench/_lockstep_probe.py agent --id I --connect tcp/127.0.0.1:PORT ...
    python bench/_lockstep_probe.py world --agents N --connect tcp/127.0.0.1:PORT ...

Each prints one JSON line on stdout when it ends (the router on SIGTERM), including its peak
RSS (``VmHWM`` of ``/proc/self/status``, KiB).  The world handshakes before timing: it
waits for every agent's liveliness token, runs warm-up ticks, then ticks for ``--seconds``;
an agent ends on ``<prefix>/ctl/done`` or when the world's token goes away.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

BLOCK = zenoh.CongestionControl.BLOCK
DROP = zenoh.CongestionControl.DROP


def peak_rss_kib() -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def config(mode: str, *, connect: list[str] = (), listen: list[str] = ()) -> zenoh.Config:
    """What ``bus.session.make_config`` builds for ``wolfpack up``'s children."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def emit(record: dict) -> None:
    record["peak_rss_kib"] = peak_rss_kib()
    sys.stdout.write(json.dumps(record) + "\n")
    sys.stdout.flush()


# -- router ------------------------------------------------------------------------------------
def run_router(args: argparse.Namespace) -> None:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    t0 = time.monotonic()
    with zenoh.open(config("router", listen=[args.listen])):
        while not stop.wait(0.2):
            pass
    emit({"role": "router", "seconds": round(time.monotonic() - t0, 3)})


# -- agent -------------------------------------------------------------------------------------
def run_agent(args: argparse.Namespace) -> None:
    p, i = args.prefix, args.id
    tail = i.to_bytes(4, "little") + bytes(max(0, args.act_bytes - 12))
    done = threading.Event()
    replies = 0
    with zenoh.open(config("peer", connect=[args.connect])) as s:
        pub = s.declare_publisher(f"{p}/agent/{i}/act", congestion_control=BLOCK, express=True)

        def on_obs(sample: zenoh.Sample) -> None:
            nonlocal replies
            data = sample.payload.to_bytes()
            replies += 1
            pub.put(data[:8] + tail)

        def on_world(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                done.set()

        s.declare_subscriber(f"{p}/agent/{i}/obs", on_obs)
        s.declare_subscriber(f"{p}/ctl/done", lambda _sample: done.set())
        s.liveliness().declare_subscriber(f"{p}/alive/world/0", on_world)
        token = s.liveliness().declare_token(f"{p}/alive/agent/{i}")
        deadline = time.monotonic() + args.max_seconds
        while not done.wait(0.2) and time.monotonic() < deadline:
            pass
        token.undeclare()
    emit({"role": "agent", "id": i, "replies": replies, "finished": done.is_set()})


# -- world -------------------------------------------------------------------------------------
class ProbeWorld:
    def __init__(self, session: zenoh.Session, args: argparse.Namespace) -> None:
        self.s, self.args, self.p = session, args, args.prefix
        self.n = args.agents
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._t_run: float | None = None
        self.lat: list[float] = []
        self.warm_resends = 0
        self._alive_changed = threading.Event()
        self._tick = -1
        self._pending: set[int] = set()
        self.alive: set[int] = set()
        self.stale = 0
        self.resends = 0
        self._obs_pad = bytes(max(0, args.obs_bytes - 8))
        self._state_pad = bytes(max(0, args.state_bytes - 8))

    def on_act(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        tick = int.from_bytes(data[:8], "little")
        aid = int.from_bytes(data[8:12], "little")
        with self._lock:
            if tick != self._tick or aid not in self._pending:
                self.stale += 1
                return
            self._pending.discard(aid)
            if self._pending:
                return
            # the tick is complete: account for it and publish the next one from here
            now = time.perf_counter()
            if self._t_run is not None:
                self.lat.append(now - self._t0)
                if now >= self._end:
                    self._t_stop = now
                    self._done.set()
                    return
            elif tick + 1 >= self.args.warmup:
                self.warm_resends, self.resends, self.stale = self.resends, 0, 0
                self._t_run = now
                self._end = now + self.args.seconds
            self._publish(tick + 1)

    def _publish(self, t: int) -> None:
        """Send tick ``t`` (the caller holds the lock)."""
        self._tick = t
        self._pending = set(range(self.n))
        head = t.to_bytes(8, "little")
        self._obs = head + self._obs_pad
        self._t0 = time.perf_counter()
        for pub in self._obs_pubs:
            pub.put(self._obs)
        self._state_pub.put(head + self._state_pad)

    def on_alive(self, sample: zenoh.Sample) -> None:
        aid = int(str(sample.key_expr).rsplit("/", 1)[-1])
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(aid)
            else:
                self.alive.discard(aid)
        self._alive_changed.set()

    def wait_alive(self, want: set[int], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                if self.alive == want:
                    return True
            if time.monotonic() > deadline:
                return False
            self._alive_changed.wait(0.1)
            self._alive_changed.clear()

    def resend_until_done(self) -> None:
        """Put again what got no answer for a whole ``resend_after``, until the end."""
        seen = -1
        while not self._done.wait(self.args.resend_after):
            with self._lock:
                if self._tick != seen:
                    seen = self._tick
                    continue
                late = sorted(self._pending)
                self.resends += len(late)
                for i in late:
                    self._obs_pubs[i].put(self._obs)

    def run(self) -> dict:
        s, p, n, a = self.s, self.p, self.n, self.args
        obs_pubs = [
            s.declare_publisher(f"{p}/agent/{i}/obs", congestion_control=BLOCK, express=True)
            for i in range(n)
        ]
        state_pub = s.declare_publisher(f"{p}/world/state", congestion_control=DROP)
        done_pub = s.declare_publisher(f"{p}/ctl/done", congestion_control=BLOCK)
        s.declare_subscriber(f"{p}/agent/*/act", self.on_act)
        s.liveliness().declare_subscriber(f"{p}/alive/agent/*", self.on_alive, history=True)
        token = s.liveliness().declare_token(f"{p}/alive/world/0")
        t_join = time.perf_counter()
        if not self.wait_alive(set(range(n)), a.join_timeout):
            raise SystemExit(f"probe world: agents {sorted(set(range(n)) - self.alive)} missing")
        join_s = time.perf_counter() - t_join
        self._obs_pubs, self._state_pub = obs_pubs, state_pub
        with self._lock:
            self._publish(0)
        self.resend_until_done()
        lat = self.lat
        seconds = self._t_stop - self._t_run
        warm_resends = self.warm_resends
        done_pub.put(b"done")
        self.wait_alive(set(), 5.0)
        token.undeclare()
        lat.sort()

        def pct(q: float) -> float:
            return round(lat[min(len(lat) - 1, int(q * len(lat)))] * 1e6, 1)

        return {
            "role": "world",
            "agents": n,
            "ticks": len(lat),
            "seconds": round(seconds, 3),
            "ticks_per_second": round(len(lat) / seconds, 1),
            "tick_latency_us": {
                "p50": pct(0.5),
                "p99": pct(0.99),
                "max": pct(1.0),
                "mean": round(sum(lat) / len(lat) * 1e6, 1),
            },
            "resends": self.resends,
            "stale_acts": self.stale,
            "warmup_ticks": a.warmup,
            "warmup_resends": warm_resends,
            "join_seconds": round(join_s, 3),
        }


def run_world(args: argparse.Namespace) -> None:
    with zenoh.open(config("peer", connect=[args.connect])) as s:
        record = ProbeWorld(s, args).run()
    emit(record)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="role", required=True)
    p = sub.add_parser("router", help="a zenoh-python session in router mode")
    p.add_argument("--listen", required=True, metavar="ENDPOINT")
    p.set_defaults(func=run_router)
    for role, func in (("agent", run_agent), ("world", run_world)):
        p = sub.add_parser(role, help=f"the probe's {role} (a peer)")
        p.add_argument("--connect", required=True, metavar="ENDPOINT")
        p.add_argument("--prefix", default="probe", help="key prefix (default probe)")
        p.set_defaults(func=func)
        if role == "agent":
            p.add_argument("--id", type=int, required=True)
            p.add_argument("--act-bytes", type=int, required=True)
            p.add_argument("--max-seconds", type=float, default=300.0, help="give up after")
        else:
            p.add_argument("--agents", type=int, required=True)
            p.add_argument("--obs-bytes", type=int, required=True)
            p.add_argument("--state-bytes", type=int, required=True)
            p.add_argument("--seconds", type=float, default=5.0, help="timed phase length")
            p.add_argument("--warmup", type=int, default=200, help="untimed ticks first")
            p.add_argument("--resend-after", type=float, default=0.25)
            p.add_argument("--join-timeout", type=float, default=60.0)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.func(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
