"""The world's stats across the processes a run had (``world-0.stats.json``).

A run may be served by several world processes in turn: a world restarted after a crash, a
run resumed after ``up`` stopped.  Each writes its own figures at the top of the stats file
(ticks, seconds serving, tick latency, resends, drops, ...) and, under ``whole_run``, those
of every world process of the run so far, so that a report spans the whole training.  Tick
latencies are kept as a histogram of 100 bins a decade (1 % wide), so the whole run's
percentiles are those of every tick, to within 1 %; a run served by one process reports its
exact ones.  The file is rewritten at checkpoints too (at most every few seconds), so that a
world killed outright leaves its figures up to its last checkpoint.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable

BINS_PER_DECADE = 100
SUMMED = ("ticks", "episodes", "resends", "duplicates")


def histogram(latencies: Iterable[float]) -> dict[str, int]:
    """Tick latencies (seconds) as counts per bin (``floor(100 * log10(us))``, as a string)."""
    counts: Counter = Counter()
    for s in latencies:
        us = max(s * 1e6, 1e-3)
        counts[str(math.floor(BINS_PER_DECADE * math.log10(us)))] += 1
    return dict(counts)


def _add(a: dict, b: dict) -> dict:
    out = Counter(a)
    out.update(b)
    return dict(out)


def percentiles(counts: dict[str, int]) -> dict[str, float | None]:
    """p50, p99 and max (us) of a latency histogram (each bin at its geometric middle)."""
    bins = sorted((int(k), v) for k, v in counts.items() if v)
    total = sum(v for _, v in bins)
    if not total:
        return {"p50": None, "p99": None, "max": None}

    def at(q: float) -> float:
        rank, seen = min(total - 1, int(q * total)), 0
        for b, v in bins:
            seen += v
            if seen > rank:
                return round(10 ** ((b + 0.5) / BINS_PER_DECADE), 1)
        return round(10 ** ((bins[-1][0] + 0.5) / BINS_PER_DECADE), 1)

    return {"p50": at(0.5), "p99": at(0.99), "max": at(1.0)}


def whole_run(mine: dict, latencies: Iterable[float], earlier: dict | None) -> dict:
    """The whole run's figures: this process's (``mine``, its stats as written; its tick
    ``latencies`` in seconds) added to ``earlier`` (the ``whole_run`` of the stats file this
    process found when it resumed the run, or None)."""
    hist = histogram(latencies)
    if not earlier:
        return {**_figures(mine), "processes": 1, "latency_histogram": hist}
    out = {k: earlier.get(k, 0) + mine.get(k, 0) for k in SUMMED}
    out["seconds"] = round(earlier.get("seconds", 0.0) + mine.get("seconds", 0.0), 3)
    out["ticks_per_second"] = round(out["ticks"] / out["seconds"], 1) if out["seconds"] else None
    merged = _add(earlier.get("latency_histogram", {}), hist)
    out["tick_latency_us"] = percentiles(merged)
    out["drops"] = _add(earlier.get("drops") or {}, mine.get("drops") or {})
    out["recoveries"] = list(earlier.get("recoveries", [])) + list(mine.get("recoveries", []))
    out["processes"] = earlier.get("processes", 1) + 1
    out["latency_histogram"] = merged
    return out


def _figures(stats: dict) -> dict:
    keep = (*SUMMED, "seconds", "ticks_per_second", "tick_latency_us", "drops", "recoveries")
    return {k: stats[k] for k in keep if k in stats}
