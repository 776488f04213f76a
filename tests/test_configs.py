"""The shipped Zenoh configs load and really connect (real sessions, no network mocks)."""

import json
import time
from pathlib import Path

import pytest

from bus.net import free_port
from bus.session import make_config, open_session

CONFIGS = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"


@pytest.mark.parametrize(
    "name,mode", [("router", "router"), ("peer", "peer"), ("client", "client")]
)
def test_configs_parse_with_the_documented_mode(name, mode):
    conf = json.loads(str(make_config(CONFIGS / f"{name}.json5")))
    assert conf["mode"] == mode
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["transport"]["shared_memory"]["enabled"] is False  # no 16 MiB pools mapped
    override = json.loads(str(make_config(CONFIGS / f"{name}.json5", connect=["tcp/10.0.0.9:1"])))
    assert override["connect"]["endpoints"] == ["tcp/10.0.0.9:1"]


def test_router_config_with_client_and_peer_configs_exchange_messages():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = open_session(make_config(CONFIGS / "router.json5", listen=[endpoint]))
    try:
        got = []
        with (
            open_session(make_config(CONFIGS / "client.json5", connect=[endpoint])) as client,
            open_session(make_config(CONFIGS / "peer.json5", connect=[endpoint])) as peer,
        ):
            client.declare_subscriber(
                "wolfpack/cfg/test", lambda s: got.append(s.payload.to_bytes())
            )
            deadline = time.monotonic() + 10
            while not got and time.monotonic() < deadline:
                peer.put("wolfpack/cfg/test", b"hello")
                time.sleep(0.1)
        assert got and got[0] == b"hello"
    finally:
        router.close()


def test_a_bad_endpoint_is_a_clear_error():
    with pytest.raises(ValueError, match=r"'nonsense/1.2.3.4' is not a Zenoh endpoint: expected "
                       r"PROTOCOL/ADDRESS such as tcp/127.0.0.1:7447"):  # fmt: skip
        make_config(mode="client", connect=["nonsense/1.2.3.4"])
    with pytest.raises(ValueError, match="'7447' is not a Zenoh endpoint"):
        make_config(mode="router", listen=["7447"])
    # a well-formed endpoint nobody listens on: the session cannot open, and says where
    port = free_port()
    with pytest.raises(ConnectionError) as err:
        open_session(make_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))
    msg = str(err.value)
    assert msg.startswith("could not open a Zenoh session: ") and f"127.0.0.1:{port}" in msg
    assert ".rs:" not in msg, msg  # no Rust source locations
