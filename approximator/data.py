"""Training data for the approximators, from the agents' Q-table snapshots (section 3.4, step 8).

Every state any agent visited becomes one sample: its observation vector (the paper's
s = [x1, y1, g1, x2, y2, g2] on the grid), and for each agent its greedy action
argmax_a Q_i(s, a) (eq. 26, ties as the learner's ``greedy_action`` breaks them) and
its Q-vector.  An agent that never visited a state has no target there (``visited`` is
False, its action -1, its Q-vector NaN); models skip such entries.

Features (what the models see) are explicit: :func:`features` turns observations into the
model input with the named scheme of :data:`FEATURES`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from learner.snapshot import Snapshot, unpack_snapshot
from world.spaces import MultiDiscrete

FEATURES = ("raw", "scaled")


@dataclass(frozen=True)
class TrainingData:
    """Samples of the joint states visited by any agent, sorted by state index."""

    observations: np.ndarray  # (N, d) int64
    actions: np.ndarray  # (N, n_agents) int64; -1 where the agent never visited the state
    q: np.ndarray  # (N, n_agents, n_actions) float64; NaN where not visited
    visited: np.ndarray  # (N, n_agents) bool
    agents: tuple[int, ...]
    n_actions: int

    @property
    def n_samples(self) -> int:
        return len(self.observations)

    @property
    def n_agents(self) -> int:
        return len(self.agents)

    def __post_init__(self) -> None:
        n, k = len(self.observations), len(self.agents)
        if self.actions.shape != (n, k) or self.visited.shape != (n, k):
            raise ValueError("actions and visited must be (N, n_agents)")
        if self.q.shape != (n, len(self.agents), self.n_actions):
            raise ValueError("q must be (N, n_agents, n_actions)")


def greedy_actions(q: np.ndarray, pi: np.ndarray | None) -> np.ndarray:
    """argmax_a Q(s, a) per row (eq. 26); ties by the larger pi(s, a), then the lower index
    (exactly the learner's rule; ``pi`` None, a Q-learner's snapshot: by the lower index,
    its tied actions being equally likely under its epsilon-greedy policy)."""
    if pi is None:
        return np.argmax(q, axis=1).astype(np.int64)
    n_actions = q.shape[1]
    out = np.empty(len(q), dtype=np.int64)
    for r in range(len(q)):
        qr, pr = q[r], pi[r]
        out[r] = max(range(n_actions), key=lambda a, qr=qr, pr=pr: (qr[a], pr[a], -a))
    return out


def _state_observations(snap: Snapshot, space: MultiDiscrete) -> np.ndarray:
    d = len(space.low)
    if not snap.states:
        return np.zeros((0, d), dtype=np.int64)
    if isinstance(snap.states[0], tuple):
        obs = np.array(snap.states, dtype=np.int64)
        if obs.shape[1] != d:
            raise ValueError(f"snapshot states have width {obs.shape[1]}, the space {d}")
        return obs
    return np.array([space.unindex(int(s)) for s in snap.states], dtype=np.int64)


def from_snapshots(snapshots: Mapping[int, bytes | Snapshot], space: MultiDiscrete) -> TrainingData:
    """Samples from each agent's snapshot (``{agent id: snapshot bytes}``); ``space`` turns
    the snapshots' int states back into observations.  SnapshotError / ValueError if a
    snapshot is not valid or does not fit the space."""
    if not snapshots:
        raise ValueError("no snapshots to train on")
    agents = tuple(sorted(snapshots))
    snaps = {i: s if isinstance(s, Snapshot) else unpack_snapshot(s) for i, s in snapshots.items()}
    n_actions = {s.n_actions for s in snaps.values()}
    if len(n_actions) != 1:
        raise ValueError(f"the snapshots disagree on the number of actions: {sorted(n_actions)}")
    (na,) = n_actions
    per_agent = {}
    for i in agents:
        snap = snaps[i]
        obs = _state_observations(snap, space)
        lo, hi = np.array(space.low), np.array(space.high)
        if len(obs) and (np.any(obs < lo) or np.any(obs > hi)):
            raise ValueError(f"agent {i}'s snapshot holds states outside the observation space")
        q = snap.tables["q"]
        per_agent[i] = (obs, q, greedy_actions(q, snap.tables.get("pi")))
    # the union of visited observations, in state-index order
    keys: dict[tuple[int, ...], int] = {}
    for obs, _, _ in per_agent.values():
        for row in map(tuple, obs.tolist()):
            keys.setdefault(row, 0)
    ordered = sorted(keys, key=space.index)
    index = {k: r for r, k in enumerate(ordered)}
    n = len(ordered)
    d = len(space.low)
    observations = np.array(ordered, dtype=np.int64).reshape(n, d)
    actions = np.full((n, len(agents)), -1, dtype=np.int64)
    q = np.full((n, len(agents), na), np.nan)
    visited = np.zeros((n, len(agents)), dtype=bool)
    for col, i in enumerate(agents):
        obs, qs, acts = per_agent[i]
        rows = np.array([index[k] for k in map(tuple, obs.tolist())], dtype=np.int64)
        if len(rows):
            actions[rows, col] = acts
            q[rows, col] = qs
            visited[rows, col] = True
    return TrainingData(observations, actions, q, visited, agents, na)


def informed(data: TrainingData) -> TrainingData:
    """Only the entries whose Q-vector is not constant: a state visited but whose Q row is
    still flat (no reward has reached it) has a greedy action that only breaks a tie, which
    is noise to a regression.  Such entries become not visited; rows left empty stay."""
    flat = np.all(data.q == data.q[:, :, :1], axis=2)
    keep = data.visited & ~flat
    return replace(
        data,
        visited=keep,
        actions=np.where(keep, data.actions, -1),
        q=np.where(keep[:, :, None], data.q, np.nan),
    )


def features(observations, space: MultiDiscrete, scheme: str = "raw") -> np.ndarray:
    """Model inputs for observations (M, d): ``raw`` is the observation vector as it is (the
    paper's choice); ``scaled`` maps every element to [0, 1] by the space's bounds."""
    obs = np.asarray(observations, dtype=np.float64)
    if obs.ndim == 1:
        obs = obs[None, :]
    if scheme == "raw":
        return obs
    if scheme == "scaled":
        lo = np.array(space.low, dtype=np.float64)
        span = np.maximum(np.array(space.high, dtype=np.float64) - lo, 1.0)
        return (obs - lo) / span
    raise ValueError(f"feature scheme {scheme!r} is not known; known: {FEATURES}")


def agent_groups(visited: np.ndarray) -> list[list[int]]:
    """Columns (agents) whose visited masks are identical, grouped, so models can share one
    set of samples (on the grid every agent sees the same joint state: one group)."""
    groups: list[list[int]] = []
    masks: list[np.ndarray] = []
    for col in range(visited.shape[1]):
        for g, m in zip(groups, masks, strict=True):
            if np.array_equal(m, visited[:, col]):
                g.append(col)
                break
        else:
            groups.append([col])
            masks.append(visited[:, col])
    return groups
