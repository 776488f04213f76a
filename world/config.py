"""What a spec's ``[world]`` table says, and how to build that world.

``kind`` chooses the world (:class:`world.base.World`); the other keys either apply to every
kind (``layout``, ``agents``, ``max_steps``) or to one kind only, and setting a key of another
kind is an error, so a spec never carries a setting that does nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from world.base import World
from world.grid import MAX_AGENTS, GridTransport, load_layout, random_layout

KINDS = ("grid", "arena", "ros2")
MAX_REPLICAS = 1024  # bus.messages.MAX_REPLICAS
# Keys that only some kinds read (ros2: the arena's task on ROS 2 robots, world.ros2), and
# each kind's defaults for the shared ones.
_ARENA_TASK = ("arena", "ros2")
_ONLY = {
    "obstacles": ("grid",),
    "layout_seed": ("grid",),
    "observation": _ARENA_TASK,
    "starts": _ARENA_TASK,
    "sensor_noise": ("arena",),
    "bearing_noise": ("arena",),
    "substeps": _ARENA_TASK,
    "collision_reward": _ARENA_TASK,
    "start_clearance": _ARENA_TASK,
    "tests_share": _ARENA_TASK,
    "clock": ("ros2",),
    "namespace": ("ros2",),
    "reading_timeout": ("ros2",),
}
_DEFAULTS = {
    "grid": {"max_steps": 500},
    "arena": {
        "max_steps": 2000,
        "observation": "joint",
        "starts": "random",
        "sensor_noise": 0.0,
        "bearing_noise": 0.0,
        "substeps": 5,
        "collision_reward": 0.0,
    },
    "ros2": {
        "max_steps": 2000,
        "observation": "joint",
        "starts": "random",
        "substeps": 5,
        "collision_reward": 0.0,
        "clock": "sync",
    },
}
_MAX_AGENTS = {"grid": MAX_AGENTS, "arena": 8, "ros2": 8}
RANDOM_OBSTACLES = 6  # a random grid layout's, unless the spec says
_FLOATS = ("sensor_noise", "bearing_noise", "collision_reward", "start_clearance", "tests_share",
           "reading_timeout")  # fmt: skip


@dataclass(frozen=True)
class WorldConfig:
    """``kind = "grid"``: the transport task of section 4.1; ``kind = "arena"``: the Khepera
    room of section 4.2 (:mod:`world.arena`).

    ``layout`` is a built-in name (``paper``: ``world/layouts/paper.toml`` for the grid,
    ``world/arenas/paper.toml`` for the arena), a path to a layout TOML file, or (grid)
    ``random``: a solvable random layout of ``obstacles`` obstacles (default 6) drawn from
    ``layout_seed``, or from the run seed if unset; with a layout file ``obstacles`` is that
    file's count.  ``max_steps`` defaults to 500 (grid) and
    2,000 (arena).  Arena only: ``observation`` (``joint``: the 16 values of eq. 25;
    ``local``: a robot's own 8 and its teammates' grasp flags), ``starts`` (``random``,
    ``tests``, ``test1``..``test3``, or ``mix``: a share ``tests_share``, default 0.25, of the
    episodes from Table 2's tests and the rest random), ``start_clearance`` (random starts:
    mm between a robot's rim and walls, obstacles and the box; default 210, four moves),
    ``sensor_noise`` (mm) and ``bearing_noise`` (degrees), ``substeps`` (physics steps per
    action) and ``collision_reward``.  ``start_clearance`` and ``tests_share`` left unset
    stay out of the spec's digest (their defaults are the arena's).

    ``kind = "ros2"``: the arena's task played by robots reached over ROS 2
    (:mod:`world.ros2`, docs/ros2.md), with the arena's keys but the noise ones, and
    ``clock`` (``sync``: the synchronous sim's clock, one step per command; ``real``: real
    time), ``namespace`` (each robot's topic namespace, with ``{i}``; default
    ``robot_{i}``) and ``reading_timeout`` (seconds a step waits for its readings,
    default 5).
    """

    kind: str = "grid"
    layout: str = "paper"
    agents: int = 2
    max_steps: int | None = None
    obstacles: int | None = None
    layout_seed: int | None = None
    observation: str | None = None
    starts: str | None = None
    sensor_noise: float | None = None
    bearing_noise: float | None = None
    substeps: int | None = None
    collision_reward: float | None = None
    start_clearance: float | None = None  # random starts (arena): default 210 mm
    tests_share: float | None = None  # starts = "mix" (arena): default 0.25
    replicas: int | None = None  # copies of the task stepped each tick (None: 1, the paper's)
    clock: str | None = None  # ros2: "sync" or "real"
    namespace: str | None = None  # ros2: robot i's topics under /<namespace with {i}>/
    reading_timeout: float | None = None  # ros2: seconds to wait for a step's readings

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"world kind {self.kind!r} is not known (known: {KINDS})")
        for f in fields(self):
            owner = _ONLY.get(f.name)
            if owner is not None and self.kind not in owner and getattr(self, f.name) is not None:
                raise ValueError(
                    f"world.{f.name} applies to kind {' or '.join(map(repr, owner))} only, "
                    f"not {self.kind!r}"
                )
        for key, value in _DEFAULTS[self.kind].items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, value)
        if self.kind == "grid" and self.obstacles is None:
            object.__setattr__(self, "obstacles", self._default_obstacles())
        for key in _FLOATS:  # TOML writes 1 for 1.0: keep digests independent of that
            if getattr(self, key) is not None:
                object.__setattr__(self, key, float(getattr(self, key)))
        if self.replicas is not None:
            if not 1 <= self.replicas <= MAX_REPLICAS:
                raise ValueError(
                    f"world.replicas must be in 1..{MAX_REPLICAS}, got {self.replicas}"
                )
            if self.replicas == 1:  # the default, spelled out: same spec, same digest
                object.__setattr__(self, "replicas", None)
        top = _MAX_AGENTS[self.kind]
        if not 1 <= self.agents <= top:
            raise ValueError(f"world.agents must be in 1..{top}, got {self.agents}")
        if self.max_steps < 1:
            raise ValueError(f"world.max_steps must be >= 1, got {self.max_steps}")
        if self.obstacles is not None and self.obstacles < 0:
            raise ValueError(f"world.obstacles must be >= 0, got {self.obstacles}")
        if self.kind in _ARENA_TASK:
            self._check_arena()
        if self.kind == "ros2":
            self._check_ros2()

    def _check_ros2(self) -> None:
        if self.clock not in ("sync", "real"):
            raise ValueError(f"world.clock must be 'sync' or 'real', not {self.clock!r}")
        if self.replicas is not None:
            raise ValueError("world.replicas needs simulated worlds, not kind 'ros2' (one team)")
        if self.namespace is not None:
            _ros2_topics(self.namespace)
        if self.reading_timeout is not None and not 0.1 <= self.reading_timeout <= 600:
            raise ValueError(
                f"world.reading_timeout must be in 0.1..600 s, got {self.reading_timeout}"
            )

    def _check_arena(self) -> None:
        if self.layout == "random":
            raise ValueError("world.layout = 'random' is for the grid; the arena needs a layout")
        if self.observation not in ("joint", "local"):
            raise ValueError(
                f"world.observation must be 'joint' or 'local', not {self.observation!r}"
            )
        if not (self.starts in ("random", "tests", "mix") or self.starts.startswith("test")):
            raise ValueError(
                f"world.starts must be 'random', 'tests', 'mix' or a test name, not {self.starts!r}"
            )
        if self.tests_share is not None:
            if self.starts != "mix":
                raise ValueError("world.tests_share applies to starts = 'mix' only")
            if not 0 <= self.tests_share <= 1:
                raise ValueError(f"world.tests_share must be in 0..1, got {self.tests_share}")
        if self.start_clearance is not None:
            if self.starts not in ("random", "mix"):
                raise ValueError("world.start_clearance applies to starts 'random' and 'mix' only")
            if not 0 <= self.start_clearance <= 1000:
                raise ValueError(
                    f"world.start_clearance must be in 0..1000 mm, got {self.start_clearance}"
                )
        if not 1 <= self.substeps <= 100:
            raise ValueError(f"world.substeps must be in 1..100, got {self.substeps}")
        for key in ("sensor_noise", "bearing_noise"):
            if getattr(self, key) is not None and getattr(self, key) < 0:
                raise ValueError(f"world.{key} must be >= 0, got {getattr(self, key)}")

    def _default_obstacles(self) -> int | None:
        """A random layout's count, or the layout file's own (None if it cannot be read:
        loading the spec then says why)."""
        if self.layout == "random":
            return RANDOM_OBSTACLES
        try:
            return self.layout_obstacles(load_layout(self.layout))
        except (ValueError, OSError):
            return None

    def layout_obstacles(self, layout) -> int | None:
        """How many obstacles ``layout`` (this config's, loaded) has: the grid's; None for a
        random layout (drawn from ``obstacles``) or another kind's."""
        if self.kind != "grid" or self.layout == "random":
            return None
        return len(layout.obstacles)

    def load_layout(self) -> object:
        """The layout this config names (FileNotFoundError, ValueError if unusable)."""
        if self.kind in _ARENA_TASK:
            return _arena().load_arena(self.layout)
        return load_layout(self.layout)

    @property
    def replica_count(self) -> int:
        return self.replicas or 1

    def build_replicas(self, seed: int) -> list[World]:
        """One world per replica, all alike (a world's episodes depend on its seed and the
        episode number, and every replica plays other episodes)."""
        return [self.build(seed) for _ in range(self.replica_count)]

    def build(self, seed: int) -> World:
        """The world this config describes, its randomness (if any) drawn from ``seed``."""
        if self.kind == "ros2":
            return _ros2_world(self, seed)
        if self.kind == "arena":
            arena = _arena()
            return arena.Arena(
                arena.load_arena(self.layout),
                self.agents,
                self.max_steps,
                observation=self.observation,
                starts=self.starts,
                sensor_noise=self.sensor_noise,
                bearing_noise=self.bearing_noise,
                substeps=self.substeps,
                collision_reward=self.collision_reward,
                **(
                    {}
                    if self.start_clearance is None
                    else {"start_clearance": self.start_clearance}
                ),
                **({} if self.tests_share is None else {"tests_share": self.tests_share}),
                seed=seed,
            )
        if self.layout == "random":
            s = self.layout_seed if self.layout_seed is not None else seed
            layout = random_layout(s, n_agents=self.agents, n_obstacles=self.obstacles)
        else:
            layout = load_layout(self.layout)
        return GridTransport(layout, self.agents, self.max_steps)


def _arena():
    """world.arena, which needs pymunk (the ``arena`` extra)."""
    try:
        from world import arena
    except ModuleNotFoundError as exc:
        if exc.name != "pymunk":
            raise
        raise ModuleNotFoundError(
            "the arena world needs pymunk: pip install 'wolfpack[arena]'", name="pymunk"
        ) from None
    return arena


def _ros2_world(config: WorldConfig, seed: int) -> World:
    """world.ros2.world.Ros2World (the ``ros2`` extra: rclpy); connects on its first reset."""
    try:
        from world.ros2.world import Ros2World
    except ModuleNotFoundError as exc:
        if exc.name == "pymunk":
            raise
        raise ModuleNotFoundError(
            f"the ros2 world needs rclpy ({exc.name} is missing): pip install 'wolfpack[ros2]'",
            name=exc.name,
        ) from None
    arena = _arena()
    extra = {} if config.start_clearance is None else {"start_clearance": config.start_clearance}
    if config.tests_share is not None:
        extra["tests_share"] = config.tests_share
    if config.namespace is not None:
        extra["namespace"] = config.namespace
    if config.reading_timeout is not None:
        extra["timeout"] = config.reading_timeout
    return Ros2World(
        arena.load_arena(config.layout),
        config.agents,
        config.max_steps,
        observation=config.observation,
        starts=config.starts,
        substeps=config.substeps,
        collision_reward=config.collision_reward,
        seed=seed,
        clock=config.clock,
        **extra,
    )


def _ros2_topics(namespace: str) -> None:
    """A namespace that makes ROS 2 names (checked without rclpy: the same rule as
    world.ros2.contract.Topics)."""
    if "{i}" not in namespace:
        raise ValueError(f"world.namespace needs {{i}} (the robot's index), got {namespace!r}")
    probe = namespace.format(i=0).strip("/")
    if not probe or probe[0].isdigit() or not all(c.isalnum() or c in "_/" for c in probe):
        raise ValueError(f"world.namespace {namespace!r} does not make a ROS 2 name")
