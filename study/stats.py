"""Aggregates over seeds with honest intervals (Agarwal, Schwarzer, Castro, Courville and
Bellemare, "Deep reinforcement learning at the edge of the statistical precipice", NeurIPS
2021): the interquartile mean (IQM: the mean of the middle 50 % of the runs), the median and
the mean, each with a 95 % **stratified bootstrap** interval, the **probability of
improvement** P(X > Y), and **performance profiles**.

Scores come as one array of runs per task (a task: a start set, a spec; one task is the
usual case).  Stratified: each task's runs are resampled on their own, the statistic taken
over all of them together.  The bootstrap is ``scipy.stats.bootstrap`` (percentile
intervals, as rliable's defaults; its generator seeded, so a report is reproducible), with
every task's runs as one of its independent samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

CONFIDENCE = 0.95
RESAMPLES = 2000
SEED = 0


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """The interquartile mean: 25 % trimmed from each end (scipy.stats.trim_mean)."""
    return sps.trim_mean(x, 0.25, axis=axis)


STATISTICS = {"iqm": iqm, "median": np.median, "mean": np.mean}


@dataclass(frozen=True)
class Estimate:
    """A statistic's value and its interval (``lo``, ``hi``; NaN when it has none: fewer
    than two runs)."""

    value: float
    lo: float
    hi: float

    def to_dict(self) -> dict:
        return {"value": _num(self.value), "lo": _num(self.lo), "hi": _num(self.hi)}


def _num(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else round(float(x), 6)


def _tasks(scores: Sequence[Sequence[float]] | np.ndarray) -> list[np.ndarray]:
    if isinstance(scores, np.ndarray) and scores.ndim == 1:
        return [scores.astype(float)]
    tasks = [np.asarray(t, dtype=float) for t in scores]
    if not tasks or any(t.ndim != 1 or not len(t) for t in tasks):
        raise ValueError("scores: one non-empty array of runs per task")
    return tasks


def _pooled(fn):
    def statistic(*samples, axis=-1):
        return fn(np.concatenate(samples, axis=axis), axis=axis)

    return statistic


def estimate(
    scores, statistic: str = "iqm", *, resamples: int = RESAMPLES, seed: int = SEED
) -> Estimate:
    """``statistic`` (iqm, median, mean) of the runs of every task together, with its 95 %
    stratified bootstrap interval."""
    tasks = _tasks(scores)
    fn = STATISTICS[statistic]
    value = float(fn(np.concatenate(tasks)))
    if min(len(t) for t in tasks) < 2:
        return Estimate(value, float("nan"), float("nan"))
    if all(np.all(t == tasks[0][0]) for t in tasks):  # every run alike: no spread to show
        return Estimate(value, value, value)
    res = sps.bootstrap(
        tuple(tasks),
        _pooled(fn),
        n_resamples=resamples,
        vectorized=True,
        confidence_level=CONFIDENCE,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    ci = res.confidence_interval
    return Estimate(value, float(ci.low), float(ci.high))


def aggregate(scores, *, resamples: int = RESAMPLES, seed: int = SEED) -> dict[str, Estimate]:
    """IQM, median and mean with their intervals."""
    return {s: estimate(scores, s, resamples=resamples, seed=seed) for s in STATISTICS}


def _p_improvement(*samples, axis=-1):
    """P(X > Y), ties counted half, averaged over tasks: samples are x_1, y_1, x_2, y_2, ..."""
    out = []
    for x, y in zip(samples[0::2], samples[1::2], strict=True):
        x = np.moveaxis(x, axis, -1)[..., :, None]
        y = np.moveaxis(y, axis, -1)[..., None, :]
        out.append((x > y).mean(axis=(-2, -1)) + 0.5 * (x == y).mean(axis=(-2, -1)))
    return np.mean(out, axis=0)


def probability_of_improvement(
    x_scores, y_scores, *, resamples: int = RESAMPLES, seed: int = SEED
) -> Estimate:
    """P(X > Y) (Agarwal et al. 2021, after the Mann-Whitney U statistic): the chance that a
    run of X on a task scores higher than a run of Y on it (ties half), averaged over the
    tasks, with its stratified bootstrap interval (X's and Y's runs of each task resampled
    apart)."""
    xs, ys = _tasks(x_scores), _tasks(y_scores)
    if len(xs) != len(ys):
        raise ValueError("X and Y need the same tasks")
    data = tuple(a for pair in zip(xs, ys, strict=True) for a in pair)
    value = float(_p_improvement(*data))
    if min(len(t) for t in data) < 2:
        return Estimate(value, float("nan"), float("nan"))
    if all(np.all(t == data[0][0]) for t in data):
        return Estimate(value, value, value)
    res = sps.bootstrap(
        data,
        _p_improvement,
        n_resamples=resamples,
        vectorized=True,
        confidence_level=CONFIDENCE,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    ci = res.confidence_interval
    return Estimate(value, float(ci.low), float(ci.high))


def performance_profile(
    scores, taus: np.ndarray, *, resamples: int = 500, seed: int = SEED
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fraction of runs scoring above each tau (the run-score distribution), with 95 %
    stratified bootstrap bands: (profile, lo, hi)."""
    tasks = _tasks(scores)
    taus = np.asarray(taus, dtype=float)

    def profile(*samples, axis=-1):
        pooled = np.moveaxis(np.concatenate(samples, axis=axis), axis, -1)
        # (..., taus): the taus first, as scipy wants a statistic's several values
        return np.moveaxis((pooled[..., None, :] > taus[:, None]).mean(axis=-1), -1, 0)

    point = profile(*tasks)
    if min(len(t) for t in tasks) < 2 or all(np.all(t == tasks[0][0]) for t in tasks):
        return point, point.copy(), point.copy()
    res = sps.bootstrap(
        tuple(tasks),
        profile,
        n_resamples=resamples,
        vectorized=True,
        confidence_level=CONFIDENCE,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    return point, np.asarray(res.confidence_interval.low), np.asarray(res.confidence_interval.high)


def curve_estimates(
    matrix: np.ndarray, *, resamples: int = 500, seed: int = SEED
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample-efficiency curve: the IQM over runs (rows) at each check (columns) with its 95 %
    bootstrap band."""
    point = iqm(matrix, axis=0)
    if matrix.shape[0] < 2:
        return point, point.copy(), point.copy()
    res = sps.bootstrap(
        (matrix,),
        lambda x, axis=-1: iqm(x, axis=axis),
        n_resamples=resamples,
        vectorized=True,
        axis=0,
        confidence_level=CONFIDENCE,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    lo, hi = np.asarray(res.confidence_interval.low), np.asarray(res.confidence_interval.high)
    flat = np.all(matrix == matrix[0], axis=0)  # a check where every run agrees
    lo[flat], hi[flat] = point[flat], point[flat]
    return point, lo, hi
