"""Benchmark: where a live viewer's time goes, per tick, without a bus.

Run from the project root, in the project's virtualenv::

    python bench/viewer_cost.py                       # 400 grid-paper episodes, paced
    python bench/viewer_cost.py --fast --profile 25   # unpaced, cProfile's top 25
    python bench/viewer_cost.py --baseline /tmp/viewer-base   # main's code too, interleaved

A real run's states, made in this process: ``grid-paper`` (2 agents, seed 0) trained by the
same lockstep and learners as ``wolfpack up``; at every tick the ``state`` message the world
would publish (lane 0: tick, episode, step, observation, rewards, frame), batched as the
world batches them (every 50 ms at ``--rate`` ticks/s), each agent's snapshot every 10
episodes, and the episode summaries.  They are fed, in the order and at the pace (unless
``--fast``) a live viewer gets them, to a real :class:`viewer.bridge.ViewerBridge` with a
real Rerun recording (file sink into a temporary directory): its draw loop every 0.25 s
decodes and checks the state batches, draws them, takes the snapshots (value maps) and the
episodes.  Timed per phase (thread CPU of the draw loop), and the process's CPU besides
(Rerun's own threads encoding and writing the recording)::

    world encode   the world's side: one ``state`` message encoded per tick (WorldState)
    decode         the viewer's: world/states batches decoded and checked (drops counted)
    draw           the ticks drawn (the world drawing's columns, ``send_columns``)
    values         value maps redrawn (after a snapshot, or teammates moved)
    snapshots      snapshots decoded (Q-tables read)
    episodes       episode summaries drawn
    rerun threads  the CPU of the process's other threads (Rerun's batcher, encoder, file sink)

With ``--baseline CHECKOUT`` the same bench runs with that checkout's modules (PYTHONPATH) in
a child process, alternating with this checkout's over ``--rounds``; the table shows both
and their ratio.  Every round also asserts every tick drawn, none missed, nothing dropped.
Data to ``bench/out/viewer_cost.json``.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import json
import os
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import ClassVar

ROOT = Path(__file__).resolve().parent.parent
BENCH = Path(__file__).resolve().parent
OUT = BENCH / "out" / "viewer_cost.json"
SPEC = ROOT / "deploy" / "specs" / "grid-paper.toml"
PHASES = ("world encode", "decode", "draw", "values", "snapshots", "episodes", "rerun threads")


def make_run(episodes: int, seed: int, rate: float) -> dict:
    """The run's messages as a viewer gets them: ``(time, kind, payload)`` in order."""
    from agents.policy import Learning
    from bus.run import EpisodeEnd, History, SnapshotMsg, StateBatch, WorldState
    from deploy.local import make_robots, play
    from deploy.spec import load_spec
    from world.episodes import Lockstep

    spec = load_spec(SPEC).with_overrides(episodes=episodes, seed=seed)
    envs = spec.world.build_replicas(spec.world_seed())
    env = envs[0]
    robots = make_robots(spec, env.n_actions, env.observation_space)
    states: list[tuple] = []  # what the world encodes for viewers, per tick

    class Watched(Lockstep):
        def views(self):
            v = super().views()
            if v[0].episode[0] is not None:
                states.append((v[0].tick, v[0].episode[0], v[0].step[0], env.kind,
                               self.observation, self.rewards, v[0].terminated[0],
                               v[0].truncated[0], env.frame()))  # fmt: skip
            return v

    loop = Watched(envs, episodes, drain_every=spec.checkpoint_every)
    events: list[tuple] = []  # (tick, kind, payload)
    done = 0

    def ended(summaries) -> None:
        nonlocal done
        for s in summaries:
            done += 1
            last = done == episodes
            msg = EpisodeEnd(s.episode, s.steps, s.returns, s.delivered, loop.tick, last)
            page = History.pack(
                agents=[0, 1],
                episodes=episodes,
                finished=done,
                tick=loop.tick,
                retained_from=0,
                first=done - 1,
                records=[msg.encode()],
            )
            events.append((loop.tick, "history", page))
            if done % spec.checkpoint_every == 0:
                for r in robots:
                    snap = SnapshotMsg(r.agent_id, done, done // spec.checkpoint_every,
                                       r.snapshot())  # fmt: skip
                    events.append((loop.tick, "snapshot", snap.encode()))

    play(loop, robots, [Learning(r) for r in robots], ended)
    # the world's side: one state message encoded per tick (as world/server/feeds.py does)
    pack = getattr(WorldState, "pack", None)
    t0 = time.thread_time()
    if pack is not None and getattr(pack, "__self__", None) is WorldState:
        encoded = [pack(*s) for s in states]
    else:
        encoded = [WorldState(*s).encode() for s in states]
    encode_s = time.thread_time() - t0
    # batched every 50 ms of ticks at `rate` ticks/s, as the world's feed batches them
    per_batch = max(1, round(rate * 0.05))
    for k in range(0, len(encoded), per_batch):
        last = states[min(k + per_batch, len(states)) - 1][0]
        events.append((last, "states", StateBatch.pack(encoded[k : k + per_batch])))
    events.sort(key=lambda e: (e[0], e[1] != "states"))
    scene = {"world": env.kind, "scene": env.scene(), "space": env.state_space.to_dict(),
             "observation_space": env.observation_space.to_dict()}  # fmt: skip
    return {"events": events, "ticks": len(states), "encode_s": encode_s, "scene": scene,
            "episodes": episodes}  # fmt: skip


def thread_cpu() -> dict[str, float]:
    """CPU seconds of each thread of this process so far, by thread name ("main" for the
    main thread; Linux, in clock ticks of 10 ms)."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path("/proc/self/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        name = "main" if task.name == str(os.getpid()) else name
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


class GcTime:
    """Thread-CPU seconds in the cyclic garbage collector, per generation."""

    def __init__(self) -> None:
        self.seconds, self.t0 = [0.0, 0.0, 0.0], 0.0
        gc.callbacks.append(self)

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self.t0 = time.thread_time()
        else:
            self.seconds[info["generation"]] += time.thread_time() - self.t0


class Timed:
    """Thread-CPU seconds spent in a bridge method (wrapped on the instance), exclusive of
    the other timed methods it calls (a value map redrawn after a batch is "values")."""

    stack: ClassVar[list] = []

    def __init__(self, bridge, name: str) -> None:
        self.fn, self.seconds, self.t0 = getattr(bridge, name), 0.0, 0.0
        setattr(bridge, name, self)

    def __call__(self, *a, **kw):
        now = time.thread_time()
        if self.stack:
            outer = self.stack[-1]
            outer.seconds += now - outer.t0
        self.stack.append(self)
        self.t0 = now
        try:
            return self.fn(*a, **kw)
        finally:
            now = time.thread_time()
            self.seconds += now - self.t0
            self.stack.pop()
            if self.stack:
                self.stack[-1].t0 = now


def view(run: dict, rate: float, paced: bool, profile: int, save: Path | None = None) -> dict:
    """Feed the run to a ViewerBridge drawing into a file recording (kept at ``save``, if
    given); per-phase CPU."""
    import rerun as rr

    from bus.keys import Keys
    from bus.run import History
    from viewer import draw
    from viewer.bridge import ViewerBridge
    from viewer.worlds import drawing_for
    from world.spaces import MultiDiscrete

    sc = run["scene"]
    with tempfile.TemporaryDirectory(prefix="wolfpack-viewer-cost-") as tmp:
        rec = rr.RecordingStream("wolfpack", recording_id="viewer-cost")
        path = save or Path(tmp) / "bench.rrd"
        rec.set_sinks(rr.FileSink(str(path), write_footer=save is not None))
        bridge = ViewerBridge(None, Keys("viewer-cost"), rec)  # no session: fed directly
        bridge.agents = [0, 1]
        bridge.state_space = MultiDiscrete.from_dict(sc["space"])
        bridge.drawing = drawing_for(sc["world"], sc["scene"], bridge.agents,
                                     MultiDiscrete.from_dict(sc["observation_space"]))  # fmt: skip
        bridge._episodes_total = run["episodes"]
        if hasattr(bridge, "prepare"):  # this branch's: what the bridge does before it joins
            bridge.prepare()
        bridge.drawing.log_static(rec)
        draw.log_series_styles(rec, bridge.agents)
        methods = (("decode", "_decode_states"), ("decode", "_check_states"),
                   ("draw", "_draw_states"), ("snapshots", "_snapshot"),
                   ("episodes", "_episodes"), ("values", "_refresh_values"))  # fmt: skip
        timers = [(n, Timed(bridge, m)) for n, m in methods if hasattr(bridge, m)]
        prof = cProfile.Profile() if profile else None
        events, k = run["events"], 0
        tick0, sim = (events[0][0] if events else 0), 0.0
        t_start = time.monotonic()
        before = thread_cpu()
        loaded = set(sys.modules)
        collector = GcTime()
        main0 = time.thread_time()
        if prof:
            prof.enable()
        while k < len(events):
            # one draw every 0.25 s of the run: everything the world published until then
            sim += bridge.draw_every
            states, histories, snaps = [], [], []
            while k < len(events) and events[k][0] <= tick0 + sim * rate:
                _, kind, payload = events[k]
                {"states": states, "history": histories, "snapshot": snaps}[kind].append(payload)
                k += 1
            drain(bridge, states)
            pages = [History.decode(p) for p in histories]
            if hasattr(bridge, "_take_states"):  # this branch's bridge: one call a draw
                bridge._episodes(*pages)
            else:
                for page in pages:
                    bridge._episodes(page)
            for p in snaps:
                bridge._snapshot(p)
            if paced and k < len(events):
                time.sleep(max(0.0, sim - (time.monotonic() - t_start)))
        if prof:
            prof.disable()
        main = time.thread_time() - main0
        rec.flush()  # what Rerun still has to encode and write
        after = thread_cpu()
        rec.disconnect()
        threads = {k: v - before.get(k, 0.0) for k, v in after.items()}
        size = path.stat().st_size
    st = bridge.stats
    assert st.ticks == run["ticks"] and st.missed == 0, (st.ticks, run["ticks"], st.missed)
    assert bridge.drops.total == 0, bridge.drops.as_dict()
    out = {n: sum(t.seconds for m, t in timers if m == n) for n, _ in methods}
    out["world encode"] = run["encode_s"]
    out["rerun threads"] = sum(v for k, v in threads.items() if k != "main")
    out["draw loop"] = main
    out["process"] = sum(threads.values())
    out["rrd_bytes"] = size
    out["threads"] = {k: round(v, 3) for k, v in sorted(threads.items(), key=lambda kv: -kv[1])}
    out["ticks"] = run["ticks"]
    out["gc_seconds"] = [round(x, 4) for x in collector.seconds]
    out["imported_mid_run"] = len(set(sys.modules) - loaded)
    if prof:
        stats = pstats.Stats(prof)
        stats.sort_stats("tottime").print_stats(profile)
    return out


def drain(bridge, payloads: list[bytes]) -> None:
    """The states part of the bridge's draw loop (``ViewerBridge._drain``), given payloads."""
    if hasattr(bridge, "_take_states"):
        bridge._take_states(payloads)
        return
    batch = []  # main's bridge: a list of WorldState objects
    for p in payloads:
        for st in bridge._decode_states(p):
            if batch and st.tick <= batch[-1].tick:
                bridge.drops.drop("state", "stale-tick", f"tick {st.tick}")
                continue
            batch.append(st)
    if batch:
        bridge._draw_states(batch)


def one(args) -> dict:
    run = make_run(args.episodes, args.seed, args.rate)
    if args.save:
        import viewer.bridge

        viewer.bridge.VALUES_EVERY = float("inf")  # value maps only for new Q-tables
    return view(run, args.rate, not args.fast, args.profile, args.save)


def compare(args) -> int:
    """Record the same run with this checkout and ``--compare``'s (unpaced, value maps
    redrawn only for new Q-tables, so that both draw the same); every entity's every column
    (but the wall-clock log_time) must be equal."""
    sys.path.insert(0, str(ROOT / "tests"))
    import rrd

    with tempfile.TemporaryDirectory(prefix="wolfpack-viewer-compare-") as tmp:
        files = {}
        for name, checkout in (("this", None), ("other", args.compare)):
            files[name] = Path(tmp) / f"{name}.rrd"
            child(args, checkout, ["--fast", "--save", str(files[name])])
        got = {n: rrd.read(f) for n, f in files.items()}
    this, other = got["this"], got["other"]
    bad = sorted(set(this) ^ set(other))
    for path in sorted(set(this) & set(other)):
        a, b = this[path], other[path]
        if (a.components, a.timelines, a.static) != (b.components, b.timelines, b.static):
            bad.append(f"{path}: components/timelines differ")
            continue
        for col in sorted(a.components | (a.timelines - {"log_time", "log_tick"})):
            if a.column(col) != b.column(col):
                bad.append(f"{path} {col}")
    rows = sum(e.rows for e in this.values())
    print(f"{len(this)} entities, {rows:,} rows: " + ("identical" if not bad else "DIFFERENT"))
    for line in bad:
        print("  differs:", line)
    return 1 if bad else 0


def child(args, checkout: Path | None, extra: tuple = ()) -> dict:
    """One round in a fresh process: this checkout's modules, or ``checkout``'s."""
    code = str(checkout or ROOT)
    env = dict(os.environ, PYTHONPATH=f"{code}{os.pathsep}{BENCH}")
    argv = [sys.executable, str(Path(__file__).resolve()), "--child", "--episodes",
            str(args.episodes), "--seed", str(args.seed), "--rate", str(args.rate)]  # fmt: skip
    if args.fast:
        argv.append("--fast")
    argv += extra
    r = subprocess.run(argv, cwd=code, env=env, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise RuntimeError(f"bench child ({code}) failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def table(rows: dict[str, list[dict]]) -> str:
    names = list(rows)
    ticks = rows[names[0]][0]["ticks"]
    head = "| phase | " + " | ".join(f"{n}: us/tick (median)" for n in names)
    lines = [head + (" | vs baseline |" if len(names) == 2 else " |")]
    lines.append("|---" * (len(names) + 1 + (len(names) == 2)) + "|")
    for phase in (*PHASES, "draw loop", "process"):
        vals = [statistics.median(r[phase] for r in rows[n]) / ticks * 1e6 for n in names]
        cells = " | ".join(f"{v:.2f}" for v in vals)
        ratio = f" | {vals[0] / vals[1]:.2f} |" if len(names) == 2 and vals[1] else " | |"
        name = f"**{phase}**" if phase == "process" else phase
        lines.append(f"| {name} | {cells}{ratio if len(names) == 2 else ' |'}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=3000.0, help="ticks/s of the run (default 3000)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--fast", action="store_true", help="do not pace the draws (as fast as it can)")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="cProfile the draw loop here: the top N functions")  # fmt: skip
    ap.add_argument("--baseline", type=Path, metavar="CHECKOUT",
                    help="also run another checkout's code in every round (e.g. a git worktree "
                    "of main), in alternation; the 'vs baseline' column")  # fmt: skip
    ap.add_argument("--compare", type=Path, metavar="CHECKOUT",
                    help="record the run with this checkout and CHECKOUT's code and compare the "
                    "recordings entity by entity (exit 1 if any value differs)")  # fmt: skip
    ap.add_argument("--save", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(one(args)))
        return 0
    if args.compare:
        return compare(args)
    if args.profile:
        res = one(args)
        print(json.dumps(res, default=str))
        return 0
    from _machine import machine_info, machine_line

    machine = machine_info()
    rows: dict[str, list[dict]] = {"this": []}
    if args.baseline:
        rows["baseline"] = []
    for r in range(args.rounds):
        order = list(rows) if r % 2 == 0 else list(reversed(rows))
        for name in order:
            res = child(args, args.baseline if name == "baseline" else None)
            rows[name].append(res)
            print(f"round {r} {name:>8}: {res['ticks']:,} ticks, draw loop "
                  f"{res['draw loop']:.2f} s, process {res['process']:.2f} s CPU, "
                  f"rrd {res['rrd_bytes'] / 2**20:.1f} MiB", flush=True)  # fmt: skip
    machine["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    print(f"\nviewer cost per tick, {args.rounds} rounds of {args.episodes} grid-paper episodes "
          f"({rows['this'][0]['ticks']:,} ticks), {args.rate:,.0f} ticks/s"
          f"{', unpaced' if args.fast else ''}")  # fmt: skip
    print(f"machine: {machine_line(machine)}; load at the end "
          f"{' '.join(str(x) for x in machine['loadavg_end'])}")  # fmt: skip
    print(table(rows))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {**vars(args), "baseline": str(args.baseline), "out": str(args.out)}
    data = {"machine": machine, "args": meta, "rows": rows}
    args.out.write_text(json.dumps(data, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
