"""The multilayer network of eq. 22 fitted on the Q-tables' greedy actions, torch on CPU.

``mode="paper"`` is the paper's network and training: sigmoid hidden layers of Table 2
(grid, 6 -> 50 -> 20 -> 10 -> 2) or Table 5 (arena, 16 -> 40 -> 25 -> 15 -> 10 -> 2), chosen
by the input width; one linear output per agent regressing its action index (1..n, as the
paper numbers them), rounded to the nearest action; plain gradient descent on the
instantaneous squared error e^2 / 2 one sample at a time (eqs. 23-24, backpropagation),
learning rate 0.08 (section 4.2), 23 epochs ("trained for 23 epoch", section 4.1), raw
observations as inputs.

``mode="ours"``: observations scaled to [0, 1] by the space's bounds, ReLU hidden layers
(128, 128), one softmax classification head per agent (cross-entropy on the greedy action),
Adam, mini-batches, early stopping on a held-out share of the samples (the weights of the
best validation epoch are kept).

Both are seeded and deterministic: the same data, options and seed give the same weights,
bit for bit (fitting runs single-threaded, with its own generator, in a forked RNG state).
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import torch
from torch import nn

from approximator.base import (
    Approximator,
    FitReport,
    ModelError,
    pack_array,
    pack_model,
    training_accuracy,
    unpack_array,
)
from approximator.data import FEATURES, TrainingData, features
from world.spaces import MultiDiscrete

PAPER_HIDDEN = {6: (50, 20, 10), 16: (40, 25, 15, 10)}  # Table 2 (grid), Table 5 (arena)
MODES = ("paper", "ours")
_DEFAULTS = {
    "paper": {"hidden": None, "epochs": 23, "learning_rate": 0.08, "features": "raw"},
    "ours": {"hidden": (128, 128), "epochs": 500, "learning_rate": 1e-2, "features": "scaled"},
}


@contextlib.contextmanager
def _one_thread():
    """Tiny networks: torch's intra-op thread pool costs far more than it gives (a forward
    pass of one state took 15 ms with two threads on a busy 2-core machine, 0.2 ms with one)."""
    threads = torch.get_num_threads()
    if threads == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@contextlib.contextmanager
def _deterministic(seed: int):
    """One thread and a private RNG state for the duration of a fit."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            yield
    finally:
        torch.set_num_threads(threads)


def build_network(n_in: int, hidden: tuple[int, ...], n_out: int, activation: str) -> nn.Sequential:
    act = {"sigmoid": nn.Sigmoid, "relu": nn.ReLU}[activation]
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers += [nn.Linear(width, h), act()]
        width = h
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers).double()


class MLPApproximator(Approximator):
    """Eq. 22 on the visited states: ``paper`` or ``ours`` (see the module docstring)."""

    method = "mlp"

    def __init__(
        self,
        mode: str = "ours",
        hidden: list[int] | tuple[int, ...] | None = None,
        epochs: int | None = None,
        learning_rate: float | None = None,
        batch_size: int = 128,
        patience: int = 25,
        holdout: float = 0.1,
        features: str | None = None,
        seed: int = 0,
    ) -> None:
        if mode not in MODES:
            raise ModelError(f"mlp mode {mode!r} is not known; known: {MODES}")
        d = _DEFAULTS[mode]
        hidden = d["hidden"] if hidden is None else tuple(int(h) for h in hidden)
        epochs = d["epochs"] if epochs is None else int(epochs)
        lr = d["learning_rate"] if learning_rate is None else float(learning_rate)
        feats = d["features"] if features is None else features
        if hidden is not None and (not hidden or any(h < 1 for h in hidden)):
            raise ModelError(f"hidden layer sizes must be positive, got {hidden}")
        if not 1 <= epochs <= 100_000:
            raise ModelError(f"epochs must be in 1..100000, got {epochs}")
        if not 0 < lr < 10:
            raise ModelError(f"learning_rate must be in (0, 10), got {lr}")
        if not 1 <= batch_size <= 1 << 20 or not 1 <= patience <= 100_000:
            raise ModelError("batch_size and patience must be positive")
        if not 0 <= holdout < 1:
            raise ModelError(f"holdout must be in [0, 1), got {holdout}")
        if feats not in FEATURES:
            raise ModelError(f"feature scheme {feats!r} is not known; known: {FEATURES}")
        self.mode = mode
        self.options = {
            "mode": mode,
            "hidden": list(hidden) if hidden is not None else None,
            "epochs": epochs,
            "learning_rate": lr,
            "batch_size": int(batch_size),
            "patience": int(patience),
            "holdout": float(holdout),
            "features": feats,
            "seed": int(seed),
        }
        self.net: nn.Sequential | None = None
        self._hidden: tuple[int, ...] = ()
        self.epochs_run = 0

    # -- shape ----------------------------------------------------------------------------
    def _make_net(self, n_in: int) -> nn.Sequential:
        hidden = self.options["hidden"]
        if hidden is None:
            hidden = PAPER_HIDDEN.get(n_in, PAPER_HIDDEN[6])
        self._hidden = tuple(hidden)
        if self.mode == "paper":
            return build_network(n_in, self._hidden, self._n_agents, "sigmoid")
        return build_network(n_in, self._hidden, self._n_agents * self._n_actions, "relu")

    # -- fitting --------------------------------------------------------------------------
    def fit(self, data: TrainingData, space: MultiDiscrete) -> FitReport:
        t0 = time.perf_counter()
        o = self.options
        self.space = space
        self._n_agents, self._n_actions = data.n_agents, data.n_actions
        if data.n_samples == 0:
            raise ModelError("no samples to fit")
        x = torch.from_numpy(features(data.observations, space, o["features"]))
        acts = torch.from_numpy(data.actions.copy())
        mask = torch.from_numpy(data.visited.copy())
        with _deterministic(o["seed"]):
            self.net = self._make_net(x.shape[1])
            gen = torch.Generator().manual_seed(o["seed"])
            if self.mode == "paper":
                self._fit_paper(x, acts, mask, gen)
            else:
                self._fit_ours(x, acts, mask, gen)
        self._fitted_on(data.observations)
        seconds = time.perf_counter() - t0
        return FitReport(
            data.n_samples, training_accuracy(self, data), seconds, {"epochs": self.epochs_run}
        )

    def _fit_paper(self, x, acts, mask, gen) -> None:
        """Eqs. 23-24: per-sample gradient descent on e^2 / 2, linear outputs."""
        net = self.net
        target = acts.double() + 1.0
        m = mask.double()
        opt = torch.optim.SGD(net.parameters(), lr=self.options["learning_rate"])
        n = len(x)
        for _ in range(self.options["epochs"]):
            for i in torch.randperm(n, generator=gen).tolist():
                opt.zero_grad()
                e = (net(x[i : i + 1]) - target[i : i + 1]) * m[i : i + 1]
                (0.5 * (e * e).sum()).backward()
                opt.step()
            self.epochs_run += 1

    def _loss(self, logits, acts, mask):
        a = self._n_actions
        logits = logits.reshape(len(logits), self._n_agents, a)
        ce = nn.functional.cross_entropy(
            logits.reshape(-1, a), acts.clamp(min=0).reshape(-1), reduction="none"
        )
        m = mask.reshape(-1).double()
        return (ce * m).sum() / m.sum().clamp(min=1.0)

    def _fit_ours(self, x, acts, mask, gen) -> None:
        o = self.options
        net = self.net
        n = len(x)
        perm = torch.randperm(n, generator=gen)
        n_val = round(o["holdout"] * n) if n >= 20 else 0
        val, train = perm[:n_val], perm[n_val:]
        opt = torch.optim.Adam(net.parameters(), lr=o["learning_rate"])
        best, best_state, waited = float("inf"), None, 0
        for _ in range(o["epochs"]):
            order = train[torch.randperm(len(train), generator=gen)]
            net.train()
            for lo in range(0, len(order), o["batch_size"]):
                b = order[lo : lo + o["batch_size"]]
                opt.zero_grad()
                self._loss(net(x[b]), acts[b], mask[b]).backward()
                opt.step()
            self.epochs_run += 1
            if n_val:
                with torch.no_grad():
                    v = float(self._loss(net(x[val]), acts[val], mask[val]))
                if v < best - 1e-9:
                    best, waited = v, 0
                    best_state = {k: t.clone() for k, t in net.state_dict().items()}
                else:
                    waited += 1
                    if waited >= o["patience"]:
                        break
        if best_state is not None:
            net.load_state_dict(best_state)

    # -- acting ---------------------------------------------------------------------------
    def outputs(self, observations) -> np.ndarray:
        """The network's raw outputs (M, width) for observations (M, d)."""
        if self.net is None:
            raise RuntimeError("fit() first")
        x = torch.from_numpy(features(observations, self.space, self.options["features"]))
        with torch.no_grad(), _one_thread():
            return self.net(x).numpy()

    def act(self, observations) -> tuple[np.ndarray, np.ndarray]:
        obs = np.asarray(observations, dtype=np.float64)
        y = self.outputs(obs)
        if self.mode == "paper":
            acts = np.clip(np.rint(y) - 1.0, 0, self._n_actions - 1).astype(np.int64)
        else:
            acts = y.reshape(len(y), self._n_agents, self._n_actions).argmax(axis=2)
        return acts.astype(np.int64), self._near(obs)

    def summary(self) -> dict:
        return {"method": self.method, **self.options, "hidden": list(self._hidden)}

    # -- persistence ----------------------------------------------------------------------
    def weights(self) -> dict[str, np.ndarray]:
        return {k: t.detach().numpy().copy() for k, t in self.net.state_dict().items()}

    def to_bytes(self) -> bytes:
        body = {
            **self._body(hidden=list(self._hidden), epochs_run=self.epochs_run),
            "weights": {k: pack_array(v) for k, v in self.weights().items()},
        }
        return pack_model(self.method, body)

    @classmethod
    def from_body(cls, body: dict) -> MLPApproximator:
        m = cls._from_common(body)
        m.options["hidden"] = list(body["hidden"])
        m.net = m._make_net(len(m.space.low))
        m.options["hidden"] = body["options"]["hidden"]
        state = {k: torch.from_numpy(unpack_array(v)) for k, v in body["weights"].items()}
        try:
            m.net.load_state_dict(state)
        except RuntimeError as exc:
            raise ModelError(f"mlp weights do not fit the network: {exc}") from exc
        m.epochs_run = int(body["epochs_run"])
        return m
