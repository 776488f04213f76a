"""What the grid's and the arena's drawings share: colours, each agent's path in the
current episode (two line strips, sent as Arrow columns)."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun.components import LineStrip2DBatch

from bus.messages import WorldState

AGENT_COLORS = ((235, 120, 20), (30, 110, 230), (30, 165, 70), (165, 55, 205))
TARGET_COLOR = (215, 35, 35)
CARRIED_COLOR = (245, 190, 0)
UNVISITED_CELL = (214, 214, 214)
METHOD_COLORS = {"kernel": (200, 40, 160), "mlp": (0, 170, 190)}

PATH_CHUNK = 16


def agent_color(i: int) -> tuple[int, int, int]:
    return AGENT_COLORS[i % len(AGENT_COLORS)]


def _ranges(starts: np.ndarray, stops: np.ndarray) -> np.ndarray:
    """concatenate(arange(a, b) for a, b in zip(starts, stops)), vectorised."""
    lens = stops - starts
    first = np.repeat(np.cumsum(lens) - lens, lens)
    return np.arange(lens.sum()) - first + np.repeat(starts, lens)


def _send_strips(rec, entity: str, indexes, parts: list, lengths: list) -> None:
    """One line strip per row, from the rows' points and counts (as Arrow, without Python
    loops over points)."""
    flat = np.concatenate(parts).astype(np.float32).reshape(-1)
    offsets = np.concatenate([[0], np.cumsum(np.concatenate(lengths))]).astype(np.int32)
    inner = pa.FixedSizeListArray.from_arrays(
        pa.array(flat), type=LineStrip2DBatch._ARROW_DATATYPE.value_type
    )
    strips = pa.ListArray.from_arrays(
        pa.array(offsets), inner, type=LineStrip2DBatch._ARROW_DATATYPE
    )
    rec.send_columns(entity, indexes=indexes, columns=rr.LineStrips2D.columns(strips=strips))


class Drawing:
    """The part of a drawing that logs each agent's path in the current episode; a drawing's
    ``__init__`` sets ``agents``, ``_offsets``, ``_paths``, ``_heads`` and ``_episode``."""

    def _log_paths(self, rec, indexes, states: Sequence[WorldState], xy: np.ndarray) -> None:
        """Each agent's whole path so far in the episode, at every tick, as two strips: the
        path up to its last multiple of PATH_CHUNK steps (``world/paths/<i>``, logged only when
        that changes) and the rest (``.../recent``, at most PATH_CHUNK points, every tick).
        Logging the whole path every tick would cost O(steps^2) per episode; this is exact at
        every tick for O(steps * (PATH_CHUNK + steps / PATH_CHUNK))."""
        b = len(states)
        starts = []  # rows where an episode starts (or the first this viewer sees of one)
        for r, s in enumerate(states):
            if s.episode != self._episode or s.step == 0:
                starts.append(r)
                self._episode = s.episode
        bounds = [*starts, b] if starts and starts[0] == 0 else [0, *starts, b]
        ticks = np.array([s.tick for s in states], dtype=np.int64)
        episodes = np.array([s.episode for s in states], dtype=np.int64)
        c = PATH_CHUNK
        for k, i in enumerate(self.agents):
            pts = xy[:, k, :].copy()
            pts[:, 0] += self._offsets[k]
            recent, recent_lens, head, head_lens, head_rows = [], [], [], [], []
            for lo, hi in itertools.pairwise(bounds):
                if lo in starts:
                    self._paths[k] = np.empty((0, 2), dtype=np.float32)
                    self._heads[k] = 0
                path = self._paths[k] = np.concatenate([self._paths[k], pts[lo:hi]])
                n = np.arange(len(path) - (hi - lo) + 1, len(path) + 1)  # points so far, per row
                h = (n - 1) // c * c + 1  # points in the head
                recent.append(path[_ranges(h - 1, n)])
                recent_lens.append(n - h + 1)
                changed = np.flatnonzero(np.diff(np.concatenate([[self._heads[k]], h])) != 0)
                if len(changed):
                    head.append(path[_ranges(np.zeros(len(changed), np.int64), h[changed])])
                    head_lens.append(h[changed])
                    head_rows.append(lo + changed)
                    self._heads[k] = int(h[-1])
            _send_strips(rec, f"world/paths/{i}/recent", indexes, recent, recent_lens)
            if head:
                rows = np.concatenate(head_rows)
                head_index = [
                    rr.TimeColumn("tick", sequence=ticks[rows]),
                    rr.TimeColumn("episode", sequence=episodes[rows]),
                ]
                _send_strips(rec, f"world/paths/{i}", head_index, head, head_lens)
