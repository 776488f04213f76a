"""Where an ``approximator/act`` round trip spends its time, stage by stage.

The same set-up as ``bench/approximator_act.py`` (router, the fitted service of a short
run, a cold copy answering with ``--answer-cache 0``, bare queryables in another process).
Then, for one state and a batch of 64, interleaved rounds of:

* in this process, the client's stages: encode the request, decode the reply;
* in this process, the service's stages on the same fitted model: decode the query, the
  model (``model.act``), the whole answer with the cache cold and warm, encode the reply;
* over the router, the transport: a bare get/reply with zenoh-python's defaults (a
  queryable with a Python callback, handed to a thread of its own; ``get`` with
  consolidation auto, iterated to its end) split into the time to the first reply and to
  the query's final message; the same with consolidation off (first reply); a bare
  queryable replying on zenoh's thread (``Callback(indirect=False)``, then ``drop``);
  and the service asked as before this issue's changes (a plain ``get`` iterated to its
  end) and through ``ApproximatorClient`` (cold and warm).

    python bench/approximator_act_stages.py [--queries 200] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import zenoh  # noqa: E402
from _machine import machine_info, machine_line  # noqa: E402
from approximator_act import COLD, QUERIES, RUN, RUNS, Bench, session, start_echo  # noqa: E402

NONE = zenoh.ConsolidationMode.NONE


def p50(f, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        out.append(time.perf_counter() - t0)
    return out


def split_get(z, key: str, payload: bytes, n: int) -> tuple[list[float], list[float]]:
    """Default get iterated to its end: (times to the first reply, times to the end)."""
    first, end = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        t1 = None
        for _reply in z.get(key, payload=payload, timeout=5.0):
            if t1 is None:
                t1 = time.perf_counter()
        t2 = time.perf_counter()
        first.append(t1 - t0)
        end.append(t2 - t0)
    return first, end


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument(
        "--out", type=Path, default=ROOT / "bench" / "out" / "approximator_act_stages.json"
    )
    args = p.parse_args(argv)
    m0 = machine_info()
    from approximator.client import ApproximatorClient
    from approximator.service import ApproximatorService, act_result_bytes
    from approximator.store import ModelStore
    from bus.approximation import ActRequest, ActResult
    from bus.keys import Keys

    n = args.queries
    out: dict[str, dict[str, list[float]]] = {}
    with Bench() as bench, session(bench.endpoint) as z:
        bench.fit(z)
        # the service's stages in this process, on the model the service loaded
        svc = ApproximatorService(None, Keys(RUN), ModelStore(RUNS / RUN / "approximator"))
        cold = ApproximatorService(
            None, Keys(RUN), ModelStore(RUNS / RUN / "approximator"), cache_states=0
        )
        model = svc._models["kernel"][0]
        sizes, reqs, replies = {}, {}, {}
        for name, states in QUERIES.items():
            reqs[name] = ActRequest(tuple(map(tuple, states)), "kernel").encode()
            reply = next(iter(z.get(Keys(RUN).approximator_act, payload=reqs[name], timeout=5)))
            replies[name] = reply.ok.payload.to_bytes()
            sizes[name] = len(replies[name])
        start_echo(bench, list(sizes.values()))
        warm_api, cold_api = ApproximatorClient(z, Keys(RUN)), ApproximatorClient(z, Keys(COLD))
        for _ in range(args.rounds):
            for name, states in QUERIES.items():
                req, rep, size = reqs[name], replies[name], sizes[name]
                st = tuple(map(tuple, states))
                obs = __import__("numpy").array(states, dtype="int64")
                msg = ActRequest.decode(req)
                ans = svc.answer(st, "kernel")
                stages = {
                    "client: encode the request": lambda st=st: ActRequest(st, "kernel").encode(),
                    "client: decode the reply": lambda rep=rep: ActResult.decode(rep),
                    "service: decode the query": lambda req=req: ActRequest.decode(req),
                    "service: the model (model.act)": lambda obs=obs: model.act(obs),
                    "service: answer, cache cold (checks, model, rows built)": (
                        lambda m=msg: cold.answer(m.states, m.method)
                    ),
                    "service: answer, cache warm": lambda m=msg: svc.answer(m.states, m.method),
                    "service: encode the reply": lambda a=ans: act_result_bytes("kernel", *a),
                }
                row = out.setdefault(name, {})
                for stage, f in stages.items():
                    f()
                    row.setdefault(stage, []).extend(p50(f, n))
                bare, direct = f"bench/echo/{size}", f"bench/echo/direct/{size}"
                first, end = split_get(z, bare, req, n)
                row.setdefault("bare get/reply, defaults: to the first reply", []).extend(first)
                row.setdefault("bare get/reply, defaults: to the final (the reference)", []).extend(
                    end
                )

                def none_first(key, req=req):
                    return z.get(key, payload=req, consolidation=NONE, timeout=5.0).recv()

                row.setdefault("bare, consolidation off, first reply", []).extend(
                    p50(lambda k=bare: none_first(k), n)
                )
                row.setdefault(
                    "bare replying on zenoh's thread + drop, consolidation off", []
                ).extend(p50(lambda k=direct: none_first(k), n))
                row.setdefault("service (cold) asked as before: get to the final", []).extend(
                    split_get(z, Keys(COLD).approximator_act, req, n)[1]
                )
                row.setdefault("service (cold) through ApproximatorClient", []).extend(
                    p50(lambda st=st: cold_api.act(st, "kernel", timeout=5.0), n)
                )
                row.setdefault("service (warm) asked as before: get to the final", []).extend(
                    split_get(z, Keys(RUN).approximator_act, req, n)[1]
                )
                row.setdefault("service (warm) through ApproximatorClient", []).extend(
                    p50(lambda st=st: warm_api.act(st, "kernel", timeout=5.0), n)
                )
    m1 = machine_info()
    print(f"{machine_line(m0)}; end load {' '.join(f'{x:.2f}' for x in m1['loadavg'])}")
    names = list(QUERIES)
    print("| stage | " + " | ".join(f"{q}: p50" for q in names) + " |")
    print("|---|" + "---:|" * len(names))
    table = {}
    for stage in out[names[0]]:
        cells = [statistics.median(out[q][stage]) * 1e6 for q in names]
        table[stage] = cells
        print(f"| {stage} | " + " | ".join(f"{c:,.1f} us" for c in cells) + " |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"machine": m0, "end_load": m1["loadavg"], "p50_us": table}, indent=1)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
