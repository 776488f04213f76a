"""What every approximator shares: its error, its fit report, its training accuracy, what it
keeps of a fit (:class:`Approximator`) and the bytes of a model file (versioned msgpack with
arrays as raw little-endian buffers, like the learner's snapshots).
:mod:`approximator.models` (the kernel, building and loading models) and
:mod:`approximator.mlp` both build on it."""

from __future__ import annotations

from dataclasses import dataclass, field

import msgpack
import numpy as np

from approximator.data import TrainingData
from approximator.kernel import NearestDistance
from world.spaces import MultiDiscrete

FORMAT = "wolfpack.approximator"
VERSION = 1


class ModelError(ValueError):
    """Bytes that are not a model this build can read, or options that make no model."""


def pack_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    return {"dtype": dt.str, "shape": list(a.shape), "data": a.astype(dt).tobytes()}


def unpack_array(d: dict) -> np.ndarray:
    try:
        return np.frombuffer(d["data"], dtype=np.dtype(d["dtype"])).reshape(d["shape"]).copy()
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"a model array is malformed: {exc}") from exc


def training_accuracy(model, data: TrainingData) -> float:
    """Share of (visited state, agent) pairs whose greedy action the model reproduces."""
    if data.n_samples == 0:
        return 0.0
    pred, _ = model.act(data.observations)
    ok = data.visited
    return float((pred[ok] == data.actions[ok]).mean()) if ok.any() else 0.0


@dataclass
class FitReport:
    samples: int
    accuracy: float
    seconds: float
    extra: dict = field(default_factory=dict)


def pack_model(method: str, body: dict) -> bytes:
    """A model file: ``method``'s ``body`` under the format and version."""
    return msgpack.packb(
        {"format": FORMAT, "version": VERSION, "method": method, "body": body}, use_bin_type=True
    )


class Approximator:
    """What both approximators keep of a fit and write into their model files: the space,
    the agents and actions, and the training states (the distance of a query to the
    nearest of them goes with every answer)."""

    options: dict
    space: MultiDiscrete | None = None
    _n_agents = 0
    _n_actions = 0
    _train_obs: np.ndarray | None = None

    @property
    def train_observations(self) -> np.ndarray:
        """The states the model was fitted on, (n, d) float64 (RuntimeError before a fit)."""
        if self._train_obs is None:
            raise RuntimeError("fit() first")
        return self._train_obs

    def _fitted_on(self, observations: np.ndarray) -> None:
        self._train_obs = observations.astype(np.float64)
        self._near = NearestDistance(self._train_obs)

    def _body(self, **fields) -> dict:
        """The model file's fields every approximator has, a model's own ``fields`` before
        the training states."""
        return {
            "options": self.options,
            "space": self.space.to_dict() if self.space else None,
            "n_agents": self._n_agents,
            "n_actions": self._n_actions,
            **fields,
            "train_obs": pack_array(self._train_obs),
        }

    @classmethod
    def _from_common(cls, body: dict):
        """A model of ``body``'s options with what :meth:`_body` wrote restored."""
        m = cls(**body["options"])
        m.space = MultiDiscrete.from_dict(body["space"])
        m._n_agents, m._n_actions = int(body["n_agents"]), int(body["n_actions"])
        m._fitted_on(unpack_array(body["train_obs"]))
        return m
