"""rosbag2 files of the contract's messages (``rosbags``, pure Python; rclpy serialises).

A :class:`BagWriter` takes (topic, message, stamp) as a publisher would and writes each
message's CDR bytes (``rclpy.serialization``: the bytes that go on the wire) into a rosbag2
directory (sqlite3, bag format 9), with each topic's type and definition from rosbags'
typestore of the matching ROS 2 release, so that ``ros2 bag play``/``info`` and rosbags'
own reader open it.
"""

from __future__ import annotations

from pathlib import Path

from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Writer
from rosbags.typesys import Stores, get_typestore

from world.ros2.contract import type_name

STORE = Stores.ROS2_KILTED  # the release of the registry's rclpy 9 and interfaces 5


class BagWriter:
    """A rosbag2 directory at ``path`` (which must not exist yet)."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path}: a rosbag2 directory is written afresh")
        self.typestore = get_typestore(STORE)
        self._writer = Writer(self.path, version=9)
        self._writer.open()
        self._connections: dict[str, object] = {}
        self.messages = 0

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, type_name(msg), typestore=self.typestore)
            self._connections[topic] = conn
        self._writer.write(conn, int(stamp_ns), serialize_message(msg))
        self.messages += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
