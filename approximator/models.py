"""Action approximators: models fitted on :class:`approximator.data.TrainingData` that give
one action per agent for any state, visited or not (section 3.4, step 8).

Every approximator has ``fit(data, space)``, ``act(observations) -> (actions, distance)``
(actions (M, n_agents), distance (M,) from each query to its nearest training state, in
observation units), ``summary()`` and ``to_bytes()``; :func:`load_model` reads the bytes
back.  Two methods: ``kernel`` (Nadaraya-Watson, eq. 18, here) and ``mlp`` (eq. 22,
:mod:`approximator.mlp`, needs torch).  The bytes are a model file of
:mod:`approximator.base`.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np

from approximator import actions
from approximator.base import (
    FORMAT,
    VERSION,
    Approximator,
    FitReport,
    ModelError,
    pack_array,
    pack_model,
    training_accuracy,
    unpack_array,
)
from approximator.data import FEATURES, TrainingData, agent_groups, features, informed
from approximator.kernel import NadarayaWatson
from world.spaces import MultiDiscrete

METHODS = ("kernel", "mlp")
SAMPLES = ("visited", "informed")


class KernelApproximator(Approximator):
    """Nadaraya-Watson on the visited states, one regression per group of agents that
    visited the same states, decoded with an action mode (:mod:`approximator.actions`)."""

    method = "kernel"

    def __init__(
        self,
        mode: str = "q",
        bandwidth: str | float = 0.5,
        estimator: str = "nw",
        features: str = "raw",
        other_weight: float = 1.0,
        element_weights: list[float] | None = None,
        samples: str = "visited",
        seed: int = 0,
    ) -> None:
        if mode not in actions.MODES:
            raise ModelError(f"kernel mode {mode!r} is not known; known: {actions.MODES}")
        self.options = {
            "mode": mode,
            "bandwidth": bandwidth,
            "estimator": estimator,
            "features": features,
            "other_weight": float(other_weight),
            "element_weights": None
            if element_weights is None
            else [float(w) for w in element_weights],
            "samples": samples,
            "seed": int(seed),
        }
        if not 0.0 < self.options["other_weight"] <= 1.0:
            raise ModelError(f"other_weight must be in (0, 1], got {other_weight}")
        ew = self.options["element_weights"]
        if ew is not None and (not ew or any(not 0 < w < 1e6 for w in ew)):
            raise ModelError("element_weights must be positive, one per element of an agent")
        if samples not in SAMPLES:
            raise ModelError(f"samples {samples!r} is not known; known: {SAMPLES}")
        if features not in FEATURES:
            raise ModelError(f"feature scheme {features!r} is not known; known: {FEATURES}")
        try:  # check the options before any data arrives
            NadarayaWatson(bandwidth, estimator=estimator)
        except ValueError as exc:
            raise ModelError(str(exc)) from exc
        self.mode = mode
        self._groups: list[tuple[list[int], np.ndarray, NadarayaWatson]] = []

    def _weights(self, col: int, d: int) -> np.ndarray:
        """Feature weights of agent ``col``: the observation is read as equal per-agent
        blocks in agent order (the paper's s = [x1, y1, g1, x2, y2, g2]); ``element_weights``
        scales the elements of every block, ``other_weight`` the other agents' blocks."""
        w = np.ones(d)
        n = self._n_agents
        ew, ow = self.options["element_weights"], self.options["other_weight"]
        if ew is None and ow == 1.0:
            return w
        if d % n:
            raise ModelError(f"an observation of {d} elements is not {n} equal agent blocks")
        block = d // n
        if ew is not None:
            if len(ew) != block:
                raise ModelError(f"element_weights needs {block} values (one agent's block)")
            w *= np.tile(ew, n)
        for j in range(n):
            if j != col:
                w[j * block : (j + 1) * block] *= ow
        return w

    def fit(self, data: TrainingData, space: MultiDiscrete) -> FitReport:
        t0 = time.perf_counter()
        o = self.options
        self.space = space
        self._n_agents, self._n_actions = data.n_agents, data.n_actions
        if o["samples"] == "informed":
            data = informed(data)
        d = data.observations.shape[1]
        shared = o["other_weight"] == 1.0
        groups = agent_groups(data.visited) if shared else [[c] for c in range(data.n_agents)]
        self._groups = []
        for cols in groups:
            rows = data.visited[:, cols[0]]
            if not rows.any():
                raise ModelError(f"agents {[data.agents[c] for c in cols]} have no samples")
            w = self._weights(cols[0], d)
            x = features(data.observations[rows], space, o["features"]) * w
            y = actions.targets(data, self.mode, cols)[rows]
            nw = NadarayaWatson(o["bandwidth"], estimator=o["estimator"], seed=o["seed"])
            self._groups.append((cols, w, nw.fit(x, y)))
        self._fitted_on(data.observations)
        seconds = time.perf_counter() - t0
        return FitReport(
            data.n_samples,
            training_accuracy(self, data),
            seconds,
            {"bandwidth": [nw.bandwidth_ for _, _, nw in self._groups]},
        )

    def act(self, observations) -> tuple[np.ndarray, np.ndarray]:
        if self.space is None:
            raise RuntimeError("fit() first")
        obs = np.asarray(observations, dtype=np.float64)
        x = features(obs, self.space, self.options["features"])
        out = np.empty((len(x), self._n_agents), dtype=np.int64)
        for cols, w, nw in self._groups:
            y = nw.predict(x * w)
            out[:, cols] = actions.decode(y, self.mode, len(cols), self._n_actions)
        return out, self._near(obs)

    def outputs(self, observations) -> np.ndarray:
        """The regression itself before decoding: (M, n_agents, width) with width 1 for
        ``paper`` and n_actions for ``vote`` / ``q`` (the smoothed Q-vectors)."""
        if self.space is None:
            raise RuntimeError("fit() first")
        x = features(
            np.asarray(observations, dtype=np.float64), self.space, self.options["features"]
        )
        width = 1 if self.mode == "paper" else self._n_actions
        out = np.empty((len(x), self._n_agents, width))
        for cols, w, nw in self._groups:
            out[:, cols, :] = nw.predict(x * w).reshape(len(x), len(cols), width)
        return out

    def summary(self) -> dict:
        return {"method": self.method, **self.options}

    # -- persistence ----------------------------------------------------------------------
    def to_bytes(self) -> bytes:
        body = {
            **self._body(),
            "groups": [
                {
                    "cols": cols,
                    "weights": pack_array(w),
                    "bandwidth_": nw.bandwidth_,
                    "X": pack_array(nw.X_),
                    "Y": pack_array(nw.Y_),
                }
                for cols, w, nw in self._groups
            ],
        }
        return pack_model(self.method, body)

    @classmethod
    def from_body(cls, body: dict) -> KernelApproximator:
        m = cls._from_common(body)
        for g in body["groups"]:
            nw = NadarayaWatson(float(g["bandwidth_"]), estimator=m.options["estimator"])
            nw.fit(unpack_array(g["X"]), unpack_array(g["Y"]))
            nw.bandwidth = m.options["bandwidth"]
            m._groups.append((list(g["cols"]), unpack_array(g["weights"]), nw))
        return m


def build_model(method: str, options: dict | None = None):
    """A fresh approximator of ``method`` with ``options`` (ModelError if they are wrong)."""
    options = dict(options or {})
    if method == "kernel":
        cls = KernelApproximator
    elif method == "mlp":
        from approximator.mlp import MLPApproximator

        cls = MLPApproximator
    else:
        raise ModelError(f"method {method!r} is not known; known: {METHODS}")
    try:
        return cls(**options)
    except TypeError as exc:
        raise ModelError(f"bad options for {method}: {exc}") from exc


def load_model(data: bytes):
    """The approximator :meth:`to_bytes` wrote; ModelError if the bytes are not one."""
    try:
        outer = msgpack.unpackb(data, raw=False)
    except Exception as exc:
        raise ModelError(f"not a model file (not msgpack: {exc})") from exc
    if not isinstance(outer, dict) or outer.get("format") != FORMAT:
        raise ModelError("not a wolfpack approximator model")
    if outer.get("version") != VERSION:
        raise ModelError(f"model version {outer.get('version')!r}; this build reads {VERSION}")
    method = outer.get("method")
    try:
        if method == "kernel":
            return KernelApproximator.from_body(outer["body"])
        if method == "mlp":
            from approximator.mlp import MLPApproximator

            return MLPApproximator.from_body(outer["body"])
    except (KeyError, TypeError) as exc:
        raise ModelError(f"{method} model is malformed: {exc!r}") from exc
    raise ModelError(f"model method {method!r} is not known")
