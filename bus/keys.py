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


# Who may do what on each key: the access-control grants of a secure run (bus/acl.py) are
# derived from this table, and Keys builds its strings from it, so a key exists in one place.
# Roles are process roles; "agent" on a key with "{id}" means that agent only.  A viewer may
# subscribe to everything of its run and query what every role may; it publishes nothing.
WORLD, AGENT, APPROXIMATOR, VIEWER = "world", "agent", "approximator", "viewer"
EVERYONE = (WORLD, AGENT, APPROXIMATOR, VIEWER)


@dataclass(frozen=True)
class Route:
    """One key of a run (relative to ``wolfpack/<run>/``; ``{id}``: an agent's id) and the
    roles that may publish / subscribe to it (``put``, ``sub``) or serve / query it
    (``serve``, ``query``)."""

    name: str
    key: str
    put: tuple[str, ...] = ()
    sub: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    query: tuple[str, ...] = ()


ROUTES: dict[str, Route] = {
    r.name: r
    for r in (
        Route("obs", "agent/{id}/obs", put=(WORLD,), sub=(AGENT, VIEWER)),
        Route("act", "agent/{id}/act", put=(AGENT,), sub=(WORLD, VIEWER)),
        Route(
            "snapshot",
            "agent/{id}/snapshot",
            put=(AGENT,),
            sub=EVERYONE,
            serve=(AGENT,),
            query=EVERYONE,
        ),
        Route("control", "agent/{id}/control", serve=(AGENT,), query=(WORLD,)),
        Route("world_state", "world/state", put=(WORLD,), sub=EVERYONE),
        Route("world_states", "world/states", put=(WORLD,), sub=EVERYONE),
        Route("world_episode", "world/episode", put=(WORLD,), sub=EVERYONE),
        Route("world_evaluation", "world/evaluation", put=(WORLD,), sub=EVERYONE),
        Route("world_info", "world/info", serve=(WORLD,), query=EVERYONE),
        Route("world_scene", "world/scene", serve=(WORLD,), query=EVERYONE),
        Route(
            "world_history",
            "world/history",
            put=(WORLD,),
            sub=EVERYONE,
            serve=(WORLD,),
            query=EVERYONE,
        ),
        Route("approximator_fit", "approximator/fit", serve=(APPROXIMATOR,), query=(WORLD,)),
        Route("approximator_act", "approximator/act", serve=(APPROXIMATOR,), query=EVERYONE),
        Route("approximator_answers", "approximator/answers", put=(APPROXIMATOR,), sub=EVERYONE),
    )
}
"""Every key of a run but the liveliness tokens ``alive/<role>/<id>`` (each process declares
its own; everyone may watch them)."""


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        check_run(self.run)

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.run}"

    def key(self, name: str, agent_id: int | str | None = None) -> str:
        """The key of route ``name`` (for agent ``agent_id``, or ``*`` for every agent)."""
        rel = ROUTES[name].key
        if "{id}" in rel:
            if agent_id is None:
                raise ValueError(f"key {name!r} names an agent: give its id (or '*')")
            rel = rel.replace("{id}", "*" if agent_id == "*" else str(int(agent_id)))
        return f"{self.root}/{rel}"

    # per agent
    def obs(self, agent_id: int) -> str:
        return self.key("obs", agent_id)

    def act(self, agent_id: int) -> str:
        return self.key("act", agent_id)

    def snapshot(self, agent_id: int) -> str:
        return self.key("snapshot", agent_id)

    def control(self, agent_id: int) -> str:
        return self.key("control", agent_id)

    @property
    def all_acts(self) -> str:
        return self.key("act", "*")

    @property
    def all_snapshots(self) -> str:
        return self.key("snapshot", "*")

    # world
    @property
    def world_state(self) -> str:
        return self.key("world_state")

    @property
    def world_states(self) -> str:
        return self.key("world_states")

    @property
    def world_episode(self) -> str:
        return self.key("world_episode")

    @property
    def world_info(self) -> str:
        return self.key("world_info")

    @property
    def world_scene(self) -> str:
        return self.key("world_scene")

    @property
    def world_history(self) -> str:
        return self.key("world_history")

    @property
    def world_evaluation(self) -> str:
        return self.key("world_evaluation")

    # the approximator service
    @property
    def approximator_fit(self) -> str:
        return self.key("approximator_fit")

    @property
    def approximator_act(self) -> str:
        return self.key("approximator_act")

    @property
    def approximator_answers(self) -> str:
        return self.key("approximator_answers")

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
