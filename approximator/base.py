"""What every approximator shares: its error, its fit report, its training accuracy and the
bytes of a model file (versioned msgpack with arrays as raw little-endian buffers, like the
learner's snapshots).  :mod:`approximator.models` (the kernel, building and loading models)
and :mod:`approximator.mlp` both build on it."""

from __future__ import annotations

from dataclasses import dataclass, field

import msgpack
import numpy as np

from approximator.data import TrainingData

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
