"""From regression outputs to one action per agent: the action modes.

``paper``  regresses each agent's action index, numbered 1..n as the paper does (section 4.1:
           "1-left, 2-right, 3-down, 4-up and 5-stand"), and rounds the estimate to the
           nearest valid index.  Averaging indices mixes unrelated actions (the mean of
           "left" and "up" is "down"), so this mode is kept to reproduce the paper.
``vote``   regresses one-hot actions per agent (the kernel weights become a vote among
           neighbouring states) and takes the argmax.
``q``      regresses each agent's Q-vector and takes the argmax (eq. 26 on the smoothed
           Q-function): the magnitudes carry how sure a neighbour was, not only its choice.
"""

from __future__ import annotations

import numpy as np

from approximator.data import TrainingData

MODES = ("paper", "vote", "q")


def targets(data: TrainingData, mode: str, cols: list[int]) -> np.ndarray:
    """The regression targets of agents ``cols`` (columns of ``data``): (N, width) floats,
    agent blocks side by side (width 1 per agent for ``paper``, n_actions otherwise)."""
    if mode == "paper":
        return data.actions[:, cols].astype(np.float64) + 1.0
    if mode == "vote":
        n, a = data.n_samples, data.n_actions
        out = np.zeros((n, len(cols), a))
        for j, c in enumerate(cols):
            acts = data.actions[:, c]
            ok = acts >= 0
            out[np.nonzero(ok)[0], j, acts[ok]] = 1.0
        return out.reshape(n, len(cols) * a)
    if mode == "q":
        return data.q[:, cols, :].reshape(data.n_samples, len(cols) * data.n_actions)
    raise ValueError(f"action mode {mode!r} is not known; known: {MODES}")


def decode(outputs: np.ndarray, mode: str, n_agents: int, n_actions: int) -> np.ndarray:
    """(M, width) regression outputs -> (M, n_agents) int actions in 0..n_actions-1."""
    if mode == "paper":
        idx = np.rint(outputs[:, :n_agents]) - 1.0
        return np.clip(idx, 0, n_actions - 1).astype(np.int64)
    if mode in ("vote", "q"):
        blocks = outputs.reshape(len(outputs), n_agents, n_actions)
        return np.argmax(blocks, axis=2).astype(np.int64)  # ties: the lowest index
    raise ValueError(f"action mode {mode!r} is not known; known: {MODES}")
