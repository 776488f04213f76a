"""What the grid's and the arena's drawings share: colours, each agent's path in the
current episode (two line strips, sent as Arrow columns), reading frames into arrays."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pyarrow as pa
import rerun as rr
from rerun.components import LineStrip2DBatch

from bus.run import StateColumns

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


@functools.cache
def value_colormap():
    """Matplotlib's viridis, which value maps are coloured with (importing matplotlib costs
    about half a second of CPU: a viewer does it before it announces itself, not mid-run)."""
    import matplotlib

    return matplotlib.colormaps["viridis"]


def value_colors(values: list[float]) -> np.ndarray:
    """(len(values), 3) uint8: each value's viridis colour, the values scaled to their range
    and square-rooted (most values are small); one colour-map call for all of them."""
    lo, hi = min(values), max(values)
    span = hi - lo if hi > lo else 1.0
    rgba = value_colormap()([((v - lo) / span) ** 0.5 for v in values])
    return np.rint(255 * rgba[:, :3]).astype(np.uint8)


def lists_of(values: list, width: int, what: str) -> list:
    """The elements of ``values``, each a list of ``width`` elements, in one list;
    ValueError unless they all are."""
    if set(map(type, values)) != {list} or set(map(len, values)) != {width}:
        raise ValueError(f"{what} must be lists of {width}")
    return list(itertools.chain.from_iterable(values))


def int_array(values: list, what: str) -> np.ndarray:
    """``values`` (ints, not bools) as an int64 array; ValueError if any is not an int."""
    if set(map(type, values)) != {int}:
        raise ValueError(f"{what} must be ints")
    try:
        return np.array(values, dtype=np.int64)
    except OverflowError:
        raise ValueError(f"{what} outside the 64-bit range") from None


class Drawing:
    """The part of a drawing that logs each agent's path in the current episode; a drawing's
    ``__init__`` sets ``agents``, ``_offsets``, ``_paths``, ``_heads`` and ``_episode``."""

    def _log_paths(self, rec, indexes, cols: StateColumns, xy: np.ndarray) -> None:
        """Each agent's whole path so far in the episode, at every tick, as two strips: the
        path up to its last multiple of PATH_CHUNK steps (``world/paths/<i>``, logged only when
        that changes) and the rest (``.../recent``, at most PATH_CHUNK points, every tick).
        Logging the whole path every tick would cost O(steps^2) per episode; this is exact at
        every tick for O(steps * (PATH_CHUNK + steps / PATH_CHUNK)).  Every row at once (no
        loop over episodes): a row's path is the points from its episode's first row (or
        the part of it drawn before this batch) to its own."""
        b = len(cols)
        episode, step = cols.episode, cols.step
        rows = np.arange(b)
        # rows where an episode starts (or the first this viewer sees of one)
        start = step == 0
        start[1:] |= episode[1:] != episode[:-1]
        start[0] |= self._episode is None or int(episode[0]) != self._episode
        self._episode = int(episode[-1])
        began = np.maximum.accumulate(np.where(start, rows, -1))  # -1: before this batch
        c = PATH_CHUNK
        for k, i in enumerate(self.agents):
            pts = xy[:, k, :].copy()
            pts[:, 0] += self._offsets[k]
            carried = self._paths[k] if not start[0] else pts[:0]
            path = np.concatenate([carried, pts])
            own = rows + len(carried)  # each row's point in path
            first = np.where(began >= 0, began + len(carried), 0)  # its episode's first
            n = own - first + 1  # points so far, per row
            h = (n - 1) // c * c + 1  # points in the head
            before = np.empty(b, dtype=np.int64)  # the head of the row before
            before[1:] = h[:-1]
            before[0] = 0 if start[0] else self._heads[k]
            before[start] = 0
            _send_strips(rec, f"world/paths/{i}/recent", indexes,
                         [path[_ranges(first + h - 1, own + 1)]], [n - h + 1])  # fmt: skip
            changed = np.flatnonzero(h != before)
            if len(changed):
                head_index = [
                    rr.TimeColumn("tick", sequence=cols.tick[changed]),
                    rr.TimeColumn("episode", sequence=episode[changed]),
                ]
                heads = path[_ranges(first[changed], first[changed] + h[changed])]
                _send_strips(rec, f"world/paths/{i}", head_index, [heads], [h[changed]])
            self._heads[k] = int(h[-1])
            self._paths[k] = path[first[-1] :].copy()
