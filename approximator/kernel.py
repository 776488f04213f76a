"""Nadaraya-Watson kernel regression (paper section 3.2, eqs. 16-21), pure numpy.

Given samples (x_t, y_t), the estimate at a query x is eq. 18::

    y(x) = sum_t K(x, x_t) y_t / sum_t K(x, x_t),     K(x, x_t) = exp(-|x - x_t|^2 / (2 sigma^2))

with the Gaussian kernel of eq. 17 on the Euclidean distance (its constant ``a`` cancels).
``estimator="pc"`` is the Priestley-Chao form of eq. 19, for designs that fill their region
evenly: each sample stands for an equal share V / N of the volume V of the samples' bounding
box (dimensions without spread count 1), and the normalised Gaussian density replaces the
ratio::

    y(x) = (V / N) sum_t K_sigma(x - x_t) y_t,
    K_sigma(u) = (2 pi sigma^2)^(-d/2) exp(-|u|^2 / (2 sigma^2))

Bandwidth: a float is sigma itself; ``"paper"`` is eq. 21, sigma = N / (20 sqrt(2 ln 2)) (the
full width at half maximum of eq. 20 set to N / 10); ``"cv"`` picks sigma from
:data:`CV_FACTORS` times the median nearest-neighbour distance of the samples by leave-one-out
cross-validation (mean squared error of eq. 18 at each sample from all the others; at most
``cv_samples`` samples are held out, chosen with ``seed``).

No feature scaling happens here: X is used as given (the caller decides the features, see
``approximator.data``).  Queries are processed in chunks so that no more than about
``chunk_bytes`` of kernel weights exist at once, whatever the number of queries; the
weights of each query are shifted by its largest log-weight before ``exp``, so a query far
from every sample (where every weight underflows) still gets a finite answer: the average
of its nearest samples.
"""

from __future__ import annotations

import math

import numpy as np

CV_FACTORS = (0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0, 5.6, 8.0)
KERNELS = ("gaussian",)
ESTIMATORS = ("nw", "pc")
DEFAULT_CHUNK_BYTES = 32 * 1024 * 1024
LOG_FLOOR = -60.0  # log-weights relative to a query's largest are clipped here (eq. 18 only)


def paper_bandwidth(n_samples: int) -> float:
    """Eq. 21: sigma = N / (20 sqrt(2 ln 2))."""
    return n_samples / (20.0 * math.sqrt(2.0 * math.log(2.0)))


def _as_2d(a, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-d array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds NaN or infinite values")
    return arr


class NadarayaWatson:
    """Kernel regression of Y on X (eq. 18, or eq. 19 with ``estimator="pc"``).

    ``fit(X, Y)`` stores the samples (X: (N, d), Y: (N, k)); ``predict(Xq)`` gives (M, k);
    ``bandwidth_`` is the sigma actually used.
    """

    def __init__(
        self,
        bandwidth: str | float = "paper",
        kernel: str = "gaussian",
        estimator: str = "nw",
        *,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        cv_samples: int = 2000,
        seed: int = 0,
    ) -> None:
        if kernel not in KERNELS:
            raise ValueError(f"kernel {kernel!r} is not known; known: {KERNELS}")
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator {estimator!r} is not known; known: {ESTIMATORS}")
        if isinstance(bandwidth, str):
            if bandwidth not in ("paper", "cv"):
                raise ValueError(f"bandwidth must be 'paper', 'cv' or a float, got {bandwidth!r}")
        else:
            bw = float(bandwidth)
            if not (math.isfinite(bw) and bw > 0):
                raise ValueError(f"bandwidth must be a positive finite float, got {bandwidth!r}")
        if chunk_bytes < 8:
            raise ValueError("chunk_bytes must be at least 8")
        self.bandwidth = bandwidth
        self.kernel = kernel
        self.estimator = estimator
        self.chunk_bytes = int(chunk_bytes)
        self.cv_samples = int(cv_samples)
        self.seed = int(seed)
        self.bandwidth_: float | None = None
        self.cv_scores_: dict[float, float] | None = None

    # -- fitting --------------------------------------------------------------------------
    def fit(self, X, Y) -> NadarayaWatson:
        X = _as_2d(X, "X")
        Y = _as_2d(Y, "Y")
        if len(X) != len(Y):
            raise ValueError(f"X has {len(X)} rows but Y has {len(Y)}")
        if len(X) == 0:
            raise ValueError("cannot fit on zero samples")
        self.X_ = np.ascontiguousarray(X)
        self.Y_ = np.ascontiguousarray(Y)
        self._x2 = np.einsum("ij,ij->i", self.X_, self.X_)
        self._xt = np.ascontiguousarray(self.X_.T)
        # [Y, 1]: one matrix product gives the weighted sums and the sum of weights
        self._y1 = np.hstack([self.Y_, np.ones((len(Y), 1))])
        spread = X.max(axis=0) - X.min(axis=0)
        self._volume = float(np.prod(np.where(spread > 0, spread, 1.0)))
        if self.bandwidth == "paper":
            self.bandwidth_ = paper_bandwidth(len(X))
        elif self.bandwidth == "cv":
            self.bandwidth_ = self._cross_validate()
        else:
            self.bandwidth_ = float(self.bandwidth)
        return self

    @property
    def n_samples(self) -> int:
        return len(self.X_)

    def _check_query(self, Xq) -> np.ndarray:
        if self.bandwidth_ is None:
            raise RuntimeError("fit() first")
        Xq = _as_2d(Xq, "Xq")
        if Xq.shape[1] != self.X_.shape[1]:
            raise ValueError(f"queries have {Xq.shape[1]} features, the samples {self.X_.shape[1]}")
        return Xq

    def _rows_per_chunk(self) -> int:
        return max(1, self.chunk_bytes // (8 * self.n_samples))

    def _sq_dist(self, q: np.ndarray, out: np.ndarray) -> np.ndarray:
        """|q_i - x_t|^2 for a chunk of queries, into ``out`` (clipped at 0: the expansion
        |q|^2 + |x|^2 - 2 q.x can go slightly negative in floating point)."""
        np.matmul(q, self._xt, out=out)
        out *= -2.0
        out += self._x2
        out += np.einsum("ij,ij->i", q, q)[:, None]
        np.maximum(out, 0.0, out=out)
        return out

    # -- prediction -----------------------------------------------------------------------
    def predict(self, Xq) -> np.ndarray:
        """Eq. 18 (or 19) at every row of ``Xq``: an (M, k) array, always finite."""
        Xq = self._check_query(Xq)
        out = np.empty((len(Xq), self.Y_.shape[1]))
        self._predict_into(Xq, out, None)
        return out

    def predict_with_distance(self, Xq) -> tuple[np.ndarray, np.ndarray]:
        """``predict`` and the Euclidean distance from each query to its nearest sample."""
        Xq = self._check_query(Xq)
        out = np.empty((len(Xq), self.Y_.shape[1]))
        dist = np.empty(len(Xq))
        self._predict_into(Xq, out, dist)
        return out, dist

    def _predict_into(self, Xq: np.ndarray, out: np.ndarray, dist: np.ndarray | None) -> None:
        step = self._rows_per_chunk()
        n = self.n_samples
        buf = np.empty((min(step, len(Xq)), n))
        inv = -0.5 / (self.bandwidth_ * self.bandwidth_)
        pc = self.estimator == "pc"
        d = self.X_.shape[1]
        if pc:
            scale = self._volume / n * (2.0 * math.pi * self.bandwidth_**2) ** (-d / 2.0)
        for lo in range(0, len(Xq), step):
            q = Xq[lo : lo + step]
            w = self._sq_dist(q, buf[: len(q)])
            dmin = w.min(axis=1)
            if dist is not None:
                dist[lo : lo + len(q)] = np.sqrt(dmin)
            w *= inv  # log-weights
            if pc:
                np.exp(w, out=w)
                out[lo : lo + len(q)] = scale * (w @ self.Y_)
                continue
            w -= (dmin * inv)[:, None]  # the largest log-weight of each row becomes 0
            # weights below e^-60 of the largest change nothing beyond rounding; clipping
            # them keeps exp off its (very slow) subnormal path
            np.maximum(w, LOG_FLOOR, out=w)
            np.exp(w, out=w)
            s = w @ self._y1
            out[lo : lo + len(q)] = s[:, :-1] / s[:, -1:]  # the sum is >= 1: no 0/0

    # -- bandwidth by cross-validation ----------------------------------------------------
    def nearest_neighbour_distance(self) -> float:
        """Median distance from a sample to its nearest other sample (0 if all coincide)."""
        idx = self._cv_rows()
        step = self._rows_per_chunk()
        near = np.empty(len(idx))
        for lo in range(0, len(idx), step):
            rows = idx[lo : lo + step]
            d2 = self._sq_dist(self.X_[rows], np.empty((len(rows), self.n_samples)))
            d2[np.arange(len(rows)), rows] = np.inf
            near[lo : lo + len(rows)] = np.sqrt(d2.min(axis=1)) if self.n_samples > 1 else 0.0
        finite = near[np.isfinite(near)]
        return float(np.median(finite)) if len(finite) else 0.0

    def _cv_rows(self) -> np.ndarray:
        n = self.n_samples
        if n <= self.cv_samples:
            return np.arange(n)
        rng = np.random.default_rng(self.seed)
        return np.sort(rng.choice(n, self.cv_samples, replace=False))

    def _cross_validate(self) -> float:
        """Leave-one-out CV of eq. 18 over CV_FACTORS x the nearest-neighbour distance."""
        if self.n_samples < 2:
            raise ValueError("bandwidth='cv' needs at least 2 samples")
        base = self.nearest_neighbour_distance()
        if base <= 0:
            base = 1.0
        rows = self._cv_rows()
        step = self._rows_per_chunk()
        candidates = [f * base for f in CV_FACTORS]
        scores = dict.fromkeys(candidates, 0.0)
        for lo in range(0, len(rows), step):
            r = rows[lo : lo + step]
            d2 = self._sq_dist(self.X_[r], np.empty((len(r), self.n_samples)))
            d2[np.arange(len(r)), r] = np.inf  # leave the sample itself out
            dmin = d2.min(axis=1)
            dmin = np.where(np.isfinite(dmin), dmin, 0.0)
            for sigma in candidates:
                inv = -0.5 / (sigma * sigma)
                w = np.exp((d2 - dmin[:, None]) * inv)
                s = w @ self._y1
                pred = s[:, :-1] / s[:, -1:]
                scores[sigma] += float(((pred - self.Y_[r]) ** 2).sum())
        self.cv_scores_ = {s: v / len(rows) for s, v in scores.items()}
        return min(candidates, key=lambda s: (self.cv_scores_[s], s))


class NearestDistance:
    """Euclidean distance from queries to the nearest of a fixed set of points, chunked."""

    def __init__(self, X, *, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> None:
        self.X = np.ascontiguousarray(_as_2d(X, "X"))
        self._xt = np.ascontiguousarray(self.X.T)
        self._x2 = np.einsum("ij,ij->i", self.X, self.X)
        self._rows = max(1, chunk_bytes // (8 * max(1, len(self.X))))

    def __call__(self, Xq) -> np.ndarray:
        Xq = _as_2d(Xq, "Xq")
        out = np.empty(len(Xq))
        if len(self.X) == 0:
            out.fill(np.inf)
            return out
        for lo in range(0, len(Xq), self._rows):
            q = Xq[lo : lo + self._rows]
            d2 = q @ self._xt
            d2 *= -2.0
            d2 += self._x2
            d2 += np.einsum("ij,ij->i", q, q)[:, None]
            out[lo : lo + len(q)] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
        return out


def nearest_distance(X, Xq, *, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> np.ndarray:
    """Euclidean distance from each row of ``Xq`` to its nearest row of ``X``, chunked."""
    return NearestDistance(X, chunk_bytes=chunk_bytes)(Xq)
