"""The layout the viewer opens with, so that the first screen makes sense without a click.

Left, large: the world (map, agents, target, this episode's paths) over one value map per
agent.  Right: the learning curves (return, steps, deliveries per episode), visited states,
rewards per tick, and the approximator's answers with their latency.  The time panel opens
collapsed on the ``episode`` timeline (switch it to ``tick`` to step through an episode); a
viewer attached to a live run follows the newest data, Rerun's default for a live source.
(rerun-sdk 0.45 removed ``TimePanel(play_state=...)``, which said "following" explicitly;
0.46 sets play state only through a client of a running native viewer, not in a blueprint.)
"""

from __future__ import annotations

import rerun.blueprint as rrb


def blueprint(drawing) -> rrb.Blueprint:
    series = [
        rrb.TimeSeriesView(origin="episode/return", name="Return per episode"),
        rrb.TimeSeriesView(origin="episode/steps", name="Steps per episode"),
        rrb.TimeSeriesView(origin="episode/delivered", name="Delivered (1) per episode"),
        rrb.TimeSeriesView(origin="learner/states", name="Visited states per agent"),
        rrb.TimeSeriesView(origin="reward", name="Reward per tick"),
    ]
    approximator = rrb.Vertical(
        rrb.TimeSeriesView(origin="approximator/latency_ms", name="Approximator latency (ms)"),
        rrb.TextLogView(origin="approximator/answers", name="Approximator answers"),
    )
    left = rrb.Vertical(
        drawing.world_view(),
        rrb.Horizontal(*drawing.value_views()),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(*series, approximator), column_shares=[3, 2]),
        rrb.TimePanel(timeline="episode", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
