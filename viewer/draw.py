"""Decoded messages in, Rerun calls out: what the viewer does with each kind of message.

Plain functions on a given :class:`rerun.RecordingStream` and a world drawing
(:mod:`viewer.worlds`), so a test can call them without a bus.  Two timelines: ``tick``
(the lockstep tick, from 0 across the run) and ``episode`` (from 0).  Per-tick data carries
both; an episode summary sits at its episode and its last tick; a snapshot at the last
episode it learned from.

Entities besides the world's own (see :mod:`viewer.worlds`)::

    episode/return/<i>     agent i's return of each episode
    episode/steps          steps of each episode
    episode/delivered      1 if the episode delivered the target, else 0
    learner/states/<i>     states agent i has visited (its Q-table rows), at each snapshot
    learner/epsilon/<i>    agent i's exploration rate, at each snapshot
    viewer/missed_ticks    ticks this viewer did not draw (it attached late, or fell behind)
    approximator/answers   each answered approximator/act query: method, model, states (text)
    approximator/latency_ms/<method>   its latency, from the query's arrival to the reply

Approximator answers sit on their own ``answer`` timeline (1, 2, ...) and at the last tick
this viewer drew (evaluation queries come after training, so they share its last tick).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr

from bus.approximation import Answer
from bus.run import EpisodeEnd, SnapshotMsg, StateColumns, WorldState
from viewer.qtable import QValues
from viewer.worlds.common import METHOD_COLORS, agent_color


def log_series_styles(rec: rr.RecordingStream, agents: Sequence[int]) -> None:
    """Names and colours of the time series (static)."""
    for i in agents:
        c = agent_color(i)
        rec.log(f"episode/return/{i}", rr.SeriesLines(colors=c, names=f"agent {i}"), static=True)
        rec.log(f"learner/states/{i}", rr.SeriesLines(colors=c, names=f"agent {i}"), static=True)
        rec.log(f"learner/epsilon/{i}", rr.SeriesLines(colors=c, names=f"agent {i}"), static=True)
    rec.log("episode/steps", rr.SeriesLines(colors=(90, 90, 90), names="steps"), static=True)
    rec.log(
        "episode/delivered",
        rr.SeriesPoints(colors=(30, 150, 60), names="delivered", markers="circle", marker_sizes=2),
        static=True,
    )
    for method, color in METHOD_COLORS.items():
        rec.log(
            f"approximator/latency_ms/{method}",
            rr.SeriesPoints(colors=color, names=method, markers="circle", marker_sizes=2),
            static=True,
        )
    rec.log(
        "viewer/missed_ticks", rr.SeriesLines(colors=(200, 60, 60), names="missed"), static=True
    )


def log_states(
    rec: rr.RecordingStream,
    drawing,
    states: StateColumns | Sequence[WorldState],
    arrays: dict | None = None,
) -> None:
    """A batch of consecutive ``state`` messages (one per tick), as columns (``arrays``:
    the drawing's ``frame_arrays`` of them, if already read)."""
    if not isinstance(states, StateColumns):
        states = StateColumns.from_states(states)
    drawing.log_ticks(rec, states, arrays)


def log_episodes(rec: rr.RecordingStream, agents: Sequence[int], records: Sequence[EpisodeEnd]):
    """Episode summaries (``episode`` messages, from the bus or from ``world/history``)."""
    if not records:
        return
    indexes = [
        rr.TimeColumn("episode", sequence=[r.episode for r in records]),
        rr.TimeColumn("tick", sequence=[r.tick for r in records]),
    ]
    returns = np.array([r.returns for r in records], dtype=np.float64).reshape(len(records), -1)
    for k, i in enumerate(agents):
        if k < returns.shape[1]:
            rec.send_columns(
                f"episode/return/{i}",
                indexes=indexes,
                columns=rr.Scalars.columns(scalars=returns[:, k]),
            )
    rec.send_columns(
        "episode/steps",
        indexes=indexes,
        columns=rr.Scalars.columns(scalars=[float(r.steps) for r in records]),
    )
    rec.send_columns(
        "episode/delivered",
        indexes=indexes,
        columns=rr.Scalars.columns(scalars=[1.0 if r.delivered else 0.0 for r in records]),
    )


def log_snapshot(rec: rr.RecordingStream, msg: SnapshotMsg, learner: QValues, *, tick: int | None):
    """One agent's snapshot: its visited states and exploration rate, at the last episode it
    learned from (``msg.episode - 1``) and, if known, that episode's last tick.  (Its value
    map is drawn by :func:`log_values`.)"""
    rec.set_time("episode", sequence=max(msg.episode - 1, 0))
    if tick is not None:
        rec.set_time("tick", sequence=tick)
    else:
        rec.disable_timeline("tick")
    rec.log(f"learner/states/{msg.agent}", rr.Scalars(float(learner.n_states)))
    rec.log(f"learner/epsilon/{msg.agent}", rr.Scalars(float(learner.epsilon)))
    rec.reset_time()


def log_values(
    rec: rr.RecordingStream, drawing, agent: int, learner: QValues, state: WorldState | None
) -> None:
    """Agent ``agent``'s value map from its latest Q-table, teammates fixed where they are in
    ``state``, at that state's tick (or without a time before any state was drawn)."""
    if state is not None:
        rec.set_time("tick", sequence=state.tick)
        rec.set_time("episode", sequence=state.episode)
    drawing.log_values(rec, agent, learner, state)
    rec.reset_time()


def log_missed(rec: rr.RecordingStream, tick: int, episode: int, missed: int) -> None:
    """How many ticks this viewer has not drawn so far (cumulative), at ``tick``."""
    rec.set_time("tick", sequence=tick)
    rec.set_time("episode", sequence=episode)
    rec.log("viewer/missed_ticks", rr.Scalars(float(missed)))
    rec.reset_time()


def log_answers(
    rec: rr.RecordingStream, drawing, msgs: Sequence[Answer], first: int, tick: int | None
) -> None:
    """Answered approximator/act queries, numbered ``first``, ``first + 1``, ... on the
    ``answer`` timeline: one text line each (method, model version, states, actions, latency),
    the latency per method, and the queried states of the last one on the map."""
    if not msgs:
        return
    numbers = list(range(first, first + len(msgs)))
    index = [rr.TimeColumn("answer", sequence=numbers)]
    if tick is not None:
        index.append(rr.TimeColumn("tick", sequence=[tick] * len(msgs)))
    texts = []
    for m in msgs:
        pairs = zip(m.states[:3], m.actions[:3], strict=False)
        shown = "; ".join(f"{list(s)} -> {list(a)}" for s, a in pairs)
        more = f" (+{len(m.states) - 3} more)" if len(m.states) > 3 else ""
        texts.append(f"{m.method} v{m.version}: {len(m.states)} state(s) in "
                     f"{m.latency_us / 1000:.2f} ms: {shown}{more}")  # fmt: skip
    lines = rr.TextLog.columns(text=texts, level=["INFO"] * len(msgs))
    rec.send_columns("approximator/answers", indexes=index, columns=lines)
    for method in sorted({m.method for m in msgs}):
        rows = [k for k, m in enumerate(msgs) if m.method == method]
        cols = [rr.TimeColumn("answer", sequence=[numbers[k] for k in rows])]
        if tick is not None:
            cols.append(rr.TimeColumn("tick", sequence=[tick] * len(rows)))
        rec.send_columns(
            f"approximator/latency_ms/{method}",
            indexes=cols,
            columns=rr.Scalars.columns(scalars=[msgs[k].latency_us / 1000 for k in rows]),
        )
    rec.set_time("answer", sequence=numbers[-1])
    if tick is not None:
        rec.set_time("tick", sequence=tick)
    drawing.log_queries(rec, msgs[-1].method, msgs[-1].states)
    rec.reset_time()
