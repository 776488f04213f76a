"""Key expressions of a run: the only place key strings are built.

Everything of run ``<run>`` lives under ``wolfpack/<run>/``::

    agent/<id>/obs        world -> agent <id>: observation, reward, end of episode
    agent/<id>/act        agent <id> -> world: its action for a tick
    agent/<id>/snapshot   agent <id>'s latest Q-table snapshot (published, and queryable)
    agent/<id>/control    queryable on agent <id>: the world's rollback to a checkpoint
    world/state           full world state each tick, for viewers
    world/states          the same states, batched (every 50 ms), for viewers
    world/episode         one summary per finished episode
    world/info            queryable: spec, agent ids, observation and action spaces
    world/scene           queryable: the world's static description, for viewers
    world/history         queryable: the map and the episode summaries so far (late viewers)
    world/evaluation      the results of the evaluation phase, once it is over
    alive/<role>/<id>     liveliness token of every process (role: world, agent, ...)
    approximator/fit      queryable of the approximator service: fit models on the snapshots
    approximator/act      queryable: actions for a batch of states
    approximator/answers  the service publishes every answered act query (for viewers)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "wolfpack"
ROLES = ("router", "world", "agent", "approximator", "viewer", "client")
_RUN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def check_run(run: str) -> str:
    if not isinstance(run, str) or not _RUN.match(run):
        raise ValueError(
            f"run name {run!r} must be 1-64 characters of letters, digits, '_', '.', '-'"
        )
    return run


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        check_run(self.run)

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.run}"

    # per agent
    def obs(self, agent_id: int) -> str:
        return f"{self.root}/agent/{int(agent_id)}/obs"

    def act(self, agent_id: int) -> str:
        return f"{self.root}/agent/{int(agent_id)}/act"

    def snapshot(self, agent_id: int) -> str:
        return f"{self.root}/agent/{int(agent_id)}/snapshot"

    def control(self, agent_id: int) -> str:
        return f"{self.root}/agent/{int(agent_id)}/control"

    @property
    def all_acts(self) -> str:
        return f"{self.root}/agent/*/act"

    # world
    @property
    def world_state(self) -> str:
        return f"{self.root}/world/state"

    @property
    def world_states(self) -> str:
        return f"{self.root}/world/states"

    @property
    def world_episode(self) -> str:
        return f"{self.root}/world/episode"

    @property
    def world_info(self) -> str:
        return f"{self.root}/world/info"

    @property
    def world_scene(self) -> str:
        return f"{self.root}/world/scene"

    @property
    def world_history(self) -> str:
        return f"{self.root}/world/history"

    @property
    def world_evaluation(self) -> str:
        return f"{self.root}/world/evaluation"

    # liveliness
    def alive(self, role: str, ident: int | str) -> str:
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; roles: {ROLES}")
        ident = str(ident)
        if not _RUN.match(ident):
            raise ValueError(f"bad process id {ident!r}")
        return f"{self.root}/alive/{role}/{ident}"

    def alive_role(self, role: str) -> str:
        return f"{self.root}/alive/{role}/*"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/**"

    @property
    def approximator(self) -> str:
        return f"{self.root}/approximator/**"

    @property
    def approximator_fit(self) -> str:
        return f"{self.root}/approximator/fit"

    @property
    def approximator_act(self) -> str:
        return f"{self.root}/approximator/act"

    @property
    def approximator_answers(self) -> str:
        return f"{self.root}/approximator/answers"

    @property
    def all_snapshots(self) -> str:
        return f"{self.root}/agent/*/snapshot"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"

    # parsing
    @staticmethod
    def alive_parts(key: str) -> tuple[str, str] | None:
        """(role, id) of a liveliness key, or None."""
        parts = str(key).split("/")
        if len(parts) == 5 and parts[0] == PREFIX and parts[2] == "alive":
            return parts[3], parts[4]
        return None
