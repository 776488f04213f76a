"""The wire contract: key expressions, versioned msgpack message schemas with validation,
and Zenoh session helpers.  Nothing outside this package builds key strings or packs
messages."""

from bus.drops import DropCounter
from bus.keys import Keys
from bus.messages import (
    SCHEMA_VERSION,
    Act,
    EpisodeEnd,
    History,
    MessageError,
    Obs,
    ReplicatedAct,
    ReplicatedObs,
    Scene,
    SnapshotMsg,
    StateBatch,
    WorldInfo,
    WorldState,
)

__all__ = [
    "SCHEMA_VERSION",
    "Act",
    "DropCounter",
    "EpisodeEnd",
    "History",
    "Keys",
    "MessageError",
    "Obs",
    "ReplicatedAct",
    "ReplicatedObs",
    "Scene",
    "SnapshotMsg",
    "StateBatch",
    "WorldInfo",
    "WorldState",
]
