"""Observation and action spaces shared by every world, agent and wire message.

An observation is a vector of small integers, element ``k`` in ``[low[k], high[k]]``.
:meth:`MultiDiscrete.index` maps it bijectively to one integer (mixed radix, first element
most significant), which is the tabular state a Q-table row is keyed by.  For the grid with
two agents that is the paper's ``|S| = (8*7*3)^2`` (section 4.1), which is 28,224 (the
paper prints 112,896).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

KNOWN_INDICES = 1 << 16  # per space: observations whose index is remembered (some 15 MB at most)


@dataclass(frozen=True)
class MultiDiscrete:
    """Integer vectors with inclusive per-element bounds ``low[k] <= o[k] <= high[k]``."""

    low: tuple[int, ...]
    high: tuple[int, ...]

    def __post_init__(self) -> None:
        if len(self.low) != len(self.high) or not self.low:
            raise ValueError("low and high must be non-empty and of equal length")
        if any(lo > hi for lo, hi in zip(self.low, self.high, strict=True)):
            raise ValueError(f"empty range in space: low={self.low} high={self.high}")
        radix = tuple(h - lo + 1 for lo, h in zip(self.low, self.high, strict=True))
        object.__setattr__(self, "_radix", radix)
        object.__setattr__(self, "_known", {})  # observation tuple -> index

    @property
    def nvec(self) -> tuple[int, ...]:
        """Number of values of each element."""
        return self._radix  # type: ignore[attr-defined]

    @property
    def size(self) -> int:
        """Number of distinct observations, |S|."""
        n = 1
        for r in self.nvec:
            n *= r
        return n

    def index(self, obs: Sequence[int]) -> int:
        """Bijective state index of ``obs`` in ``[0, size)``; ValueError if out of the space.
        The first :data:`KNOWN_INDICES` tuples indexed are remembered (every tick indexes
        every robot's observation, and they repeat)."""
        known = self._known  # type: ignore[attr-defined]
        is_tuple = obs.__class__ is tuple
        if is_tuple:
            i = known.get(obs)
            if i is not None:
                return i
        i = 0
        for o, lo, r in zip(obs, self.low, self._radix, strict=True):  # type: ignore[attr-defined]
            d = o - lo
            if not 0 <= d < r:
                raise ValueError(f"observation {tuple(obs)} outside space {self.low}..{self.high}")
            i = i * r + d
        if is_tuple and len(known) < KNOWN_INDICES:
            known[obs] = i
        return i

    def unindex(self, index: int) -> tuple[int, ...]:
        """Inverse of :meth:`index`."""
        if not 0 <= index < self.size:
            raise ValueError(f"state index {index} outside [0, {self.size})")
        out = []
        for lo, r in zip(reversed(self.low), reversed(self.nvec), strict=True):
            index, d = divmod(index, r)
            out.append(lo + d)
        return tuple(reversed(out))

    def to_dict(self) -> dict:
        return {"low": list(self.low), "high": list(self.high)}

    @classmethod
    def from_dict(cls, d: dict) -> MultiDiscrete:
        return cls(tuple(int(v) for v in d["low"]), tuple(int(v) for v in d["high"]))
