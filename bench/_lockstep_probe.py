"""Bare zenoh-python lockstep probe: the processes ``bench/lockstep_bus.py`` starts.

One world process puts an observation-sized payload on each agent's key, waits until every
agent answered the tick with an act-sized payload, and puts the next tick; no learning, no
environment and no msgpack: payloads are raw bytes of the sizes the bench computes from our
encoded messages.  How the processes are linked and how they receive is chosen per run, so
the same program measures every variant the bench tries (``--topology``, ``--callback``,
``--express``, ``--congestion``, ``--state``, ``--switch-interval``, ``--gc``)::

    topology   router   a router process; world and agents are peers connected to it (Zenoh's
                        gossip lets the peers link directly: the router carries no tick)
               client   a router process; world and agents are its clients (every message
                        takes two hops through the router)
               direct   no router: the world is a peer listening on the endpoint, agents are
                        peers connected to it
               direct-client  no router: the world listens, agents are clients of it
    callback   default  a Python function (zenoh-python runs it on a thread of its own)
               inline   ``zenoh.handlers.Callback(f, indirect=False)``: the function runs on
                        Zenoh's receiving thread
               channel  a ``FifoChannel``; the process's main thread loops on ``recv()``

Payload layout (little-endian)::

    obs    tick (8 bytes) + zero padding            world -> agent <i>
    state  tick (8 bytes) + zero padding            world -> world/state, DROP
    act    tick (8 bytes) + agent id (4) + padding  agent <i> -> world

Roles, one per process::

    python bench/_lockstep_probe.py router --listen tcp/127.0.0.1:PORT
    python bench/_lockstep_probe.py agent --id I --endpoint tcp/127.0.0.1:PORT ...
    python bench/_lockstep_probe.py world --agents N --endpoint tcp/127.0.0.1:PORT ...

Each prints one JSON line on stdout when it ends (the router on SIGTERM), including its peak
RSS (``VmHWM`` of ``/proc/self/status``, KiB).  The world handshakes before timing: it
waits for every agent's liveliness token, runs warm-up ticks, then ticks for ``--seconds``;
it also records the wall-clock time of every tick slower than 5 ms (stalls) so that the
bench can line them up with what else happened.  An agent ends on the tick ``2^64 - 1``
(the world's goodbye) or when the world's token goes away.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

CONGESTION = {"block": zenoh.CongestionControl.BLOCK, "drop": zenoh.CongestionControl.DROP}
TOPOLOGIES = ("router", "client", "direct", "direct-client")
CALLBACKS = ("default", "inline", "channel")
GOODBYE = (2**64 - 1).to_bytes(8, "little")
STALL_S = 0.005

# The variants bench/lockstep_variants.py tries: each changes these settings of REFERENCE.
REFERENCE = {
    "topology": "router",
    "callback": "default",
    "express": True,
    "congestion": "block",
    "state": True,
    "switch_interval": 0.0,
    "gc": "on",
    "work_us": 0.0,
}
VARIANTS: dict[str, dict] = {
    "same-as-up": {},  # the structure of `wolfpack up` (peers of a router)
    "router-noexpress": {"express": False},
    "router-nostate": {"state": False},
    "router-inline": {"callback": "inline"},
    "router-channel": {"callback": "channel"},
    "router-drop": {"congestion": "drop"},
    "client": {"topology": "client"},  # `wolfpack up --mode client`: through the router
    "client-inline": {"topology": "client", "callback": "inline"},
    "direct-default": {"topology": "direct"},
    "direct-noexpress": {"topology": "direct", "express": False},
    "direct-noexpress-nostate": {"topology": "direct", "express": False, "state": False},
    "direct-inline": {"topology": "direct", "callback": "inline"},
    "direct-channel": {"topology": "direct", "callback": "channel"},
    "direct-nostate": {"topology": "direct", "state": False},
    "direct-client": {"topology": "direct-client"},
    "direct-switch-1ms": {"topology": "direct", "switch_interval": 0.001},
    "direct-gc-off": {"topology": "direct", "gc": "off"},
    "same-as-up-work-10us": {"work_us": 10.0},  # what 10 us of Python per message costs
    "same-as-up-work-30us": {"work_us": 30.0},
}


def variant_settings(name: str) -> dict:
    return {**REFERENCE, **VARIANTS[name]}


def variant_argv(v: dict) -> list[str]:
    """The flags of a role for settings ``v`` (world and agents take the same)."""
    return [
        "--topology", v["topology"], "--callback", v["callback"],
        "--express", str(int(v["express"])), "--congestion", v["congestion"],
        "--switch-interval", str(v["switch_interval"]), "--gc", v["gc"],
        "--work-us", str(v["work_us"]),
    ]  # fmt: skip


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


def session_config(role: str, topology: str, endpoint: str) -> zenoh.Config:
    if topology == "router":
        return config("peer", connect=[endpoint])
    if topology == "client":
        return config("client", connect=[endpoint])
    if role == "world":  # direct topologies: the world listens
        return config("peer", listen=[endpoint])
    return config("client" if topology == "direct-client" else "peer", connect=[endpoint])


def emit(record: dict) -> None:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    record["cpu_seconds"] = round(ru.ru_utime + ru.ru_stime, 3)
    record["context_switches"] = {"voluntary": ru.ru_nvcsw, "involuntary": ru.ru_nivcsw}
    record["threads"] = len(os.listdir("/proc/self/task"))
    record["peak_rss_kib"] = peak_rss_kib()
    sys.stdout.write(json.dumps(record) + "\n")
    sys.stdout.flush()


def spin(seconds: float) -> None:
    """Busy Python work standing in for decoding, deciding and encoding (``--work-us``)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def apply_runtime_options(args: argparse.Namespace) -> None:
    if args.switch_interval:
        sys.setswitchinterval(args.switch_interval)
    if args.gc == "off":
        gc.disable()
    elif args.gc == "freeze":
        gc.freeze()


def subscribe(s: zenoh.Session, key: str, fn, kind: str):
    """A subscriber calling ``fn(sample)`` (``default``/``inline``), or one whose samples a
    thread of ours takes from a channel (``channel``: returns the thread to start)."""
    if kind == "default":
        s.declare_subscriber(key, fn)
        return None
    if kind == "inline":
        s.declare_subscriber(key, zenoh.handlers.Callback(fn, indirect=False))
        return None
    sub = s.declare_subscriber(key, zenoh.handlers.FifoChannel(1024))

    def pump() -> None:
        while True:
            try:
                sample = sub.recv()
            except Exception:  # the subscriber was undeclared: the session is closing
                return
            if fn(sample) is False:
                return

    return threading.Thread(target=pump, daemon=True, name=f"recv {key}")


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
    apply_runtime_options(args)
    p, i = args.prefix, args.id
    tail = i.to_bytes(4, "little") + bytes(max(0, args.act_bytes - 12))
    done = threading.Event()
    replies = 0
    with zenoh.open(session_config("agent", args.topology, args.endpoint)) as s:
        pub = s.declare_publisher(
            f"{p}/agent/{i}/act",
            congestion_control=CONGESTION[args.congestion],
            express=args.express,
        )

        work = args.work_us / 1e6

        def on_obs(sample: zenoh.Sample) -> bool:
            nonlocal replies
            head = sample.payload.to_bytes()[:8]
            if head == GOODBYE:
                done.set()
                return False
            replies += 1
            if work:
                spin(work)
            pub.put(head + tail)
            return True

        def on_world(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                done.set()

        pump = subscribe(s, f"{p}/agent/{i}/obs", on_obs, args.callback)
        if pump is not None:
            pump.start()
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
        self.stalls: list[tuple[float, float]] = []  # (time.time() at the tick's end, seconds)
        self.warm_resends = 0
        self._alive_changed = threading.Event()
        self._tick = -1
        self._pending: set[int] = set()
        self.alive: set[int] = set()
        self.stale = 0
        self.resends = 0
        self._work = args.work_us / 1e6
        self._obs_pad = bytes(max(0, args.obs_bytes - 8))
        self._state_pad = bytes(max(0, args.state_bytes - 8))

    def on_act(self, sample: zenoh.Sample) -> bool:
        data = sample.payload.to_bytes()
        tick = int.from_bytes(data[:8], "little")
        aid = int.from_bytes(data[8:12], "little")
        with self._lock:
            if tick != self._tick or aid not in self._pending:
                self.stale += 1
                return not self._done.is_set()
            self._pending.discard(aid)
            if self._pending:
                return True
            # the tick is complete: account for it and publish the next one from here
            now = time.perf_counter()
            if self._t_run is not None:
                dt = now - self._t0
                self.lat.append(dt)
                if dt > STALL_S:
                    self.stalls.append((time.time(), dt))
                if now >= self._end:
                    self._t_stop = now
                    self._done.set()
                    return False
            elif tick + 1 >= self.args.warmup:
                self.warm_resends, self.resends, self.stale = self.resends, 0, 0
                self._t_run = now
                self._end = now + self.args.seconds
            if self._work:
                spin(self._work)
            self._publish(tick + 1)
        return True

    def _publish(self, t: int) -> None:
        """Send tick ``t`` (the caller holds the lock)."""
        self._tick = t
        self._pending = set(range(self.n))
        head = t.to_bytes(8, "little")
        self._obs = head + self._obs_pad
        self._t0 = time.perf_counter()
        for pub in self._obs_pubs:
            pub.put(self._obs)
        if self._state_pub is not None:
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
        cc = CONGESTION[a.congestion]
        obs_pubs = [
            s.declare_publisher(f"{p}/agent/{i}/obs", congestion_control=cc, express=a.express)
            for i in range(n)
        ]
        state_pub = None
        if a.state:
            state_pub = s.declare_publisher(
                f"{p}/world/state", congestion_control=zenoh.CongestionControl.DROP
            )
        pump = subscribe(s, f"{p}/agent/*/act", self.on_act, a.callback)
        if pump is not None:
            pump.start()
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
        for pub in obs_pubs:
            pub.put(GOODBYE)
        self.wait_alive(set(), 5.0)
        token.undeclare()
        mean = sum(lat) / len(lat)
        lat.sort()

        def pct(q: float) -> float:
            return round(lat[min(len(lat) - 1, int(q * len(lat)))] * 1e6, 1)

        return {
            "role": "world",
            "agents": n,
            "variant": variant_of(a),
            "ticks": len(lat),
            "seconds": round(seconds, 3),
            "ticks_per_second": round(len(lat) / seconds, 1),
            "tick_latency_us": {
                "p50": pct(0.5),
                "p90": pct(0.9),
                "p99": pct(0.99),
                "p999": pct(0.999),
                "max": pct(1.0),
                "mean": round(mean * 1e6, 1),
            },
            "stalls": [(round(t, 4), round(d * 1e6)) for t, d in self.stalls],
            "seconds_in_stalls": round(sum(d for _, d in self.stalls), 4),
            "resends": self.resends,
            "stale_acts": self.stale,
            "warmup_ticks": a.warmup,
            "warmup_resends": warm_resends,
            "join_seconds": round(join_s, 3),
        }


def variant_of(a: argparse.Namespace) -> dict:
    return {
        "topology": a.topology,
        "callback": a.callback,
        "express": a.express,
        "congestion": a.congestion,
        "state": a.state,
        "switch_interval": a.switch_interval,
        "gc": a.gc,
        "work_us": a.work_us,
    }


def run_world(args: argparse.Namespace) -> None:
    apply_runtime_options(args)
    with zenoh.open(session_config("world", args.topology, args.endpoint)) as s:
        record = ProbeWorld(s, args).run()
    emit(record)


def _flag(v: str) -> bool:
    if v not in ("0", "1"):
        raise argparse.ArgumentTypeError("0 or 1")
    return v == "1"


def add_variant_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--topology", choices=TOPOLOGIES, default="router")
    p.add_argument("--callback", choices=CALLBACKS, default="default")
    p.add_argument("--express", type=_flag, default=True, metavar="0|1")
    p.add_argument("--congestion", choices=sorted(CONGESTION), default="block")
    p.add_argument("--switch-interval", type=float, default=0.0, help="sys.setswitchinterval")
    p.add_argument("--gc", choices=("on", "off", "freeze"), default="on")
    p.add_argument("--work-us", type=float, default=0.0,
                   help="busy Python work per message before answering (agent) or publishing "
                   "the next tick (world), microseconds")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="role", required=True)
    p = sub.add_parser("router", help="a zenoh-python session in router mode")
    p.add_argument("--listen", required=True, metavar="ENDPOINT")
    p.set_defaults(func=run_router)
    for role, func in (("agent", run_agent), ("world", run_world)):
        p = sub.add_parser(role, help=f"the probe's {role}")
        p.add_argument(
            "--endpoint", required=True, metavar="ENDPOINT",
            help="the router's endpoint, or the world's (direct topologies)",
        )  # fmt: skip
        p.add_argument("--prefix", default="probe", help="key prefix (default probe)")
        add_variant_args(p)
        p.set_defaults(func=func)
        if role == "agent":
            p.add_argument("--id", type=int, required=True)
            p.add_argument("--act-bytes", type=int, required=True)
            p.add_argument("--max-seconds", type=float, default=300.0, help="give up after")
        else:
            p.add_argument("--agents", type=int, required=True)
            p.add_argument("--obs-bytes", type=int, required=True)
            p.add_argument("--state-bytes", type=int, required=True)
            p.add_argument("--state", type=_flag, default=True, metavar="0|1",
                           help="also put a state-sized payload on world/state (DROP)")  # fmt: skip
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
