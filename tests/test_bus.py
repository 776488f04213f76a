"""The wire contract without a network: keys, schemas, validation, configs."""

import contextlib

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.drops import DropCounter
from bus.keys import Keys
from bus.messages import (
    ALL_MESSAGES,
    SCHEMA_VERSION,
    Act,
    EpisodeEnd,
    Message,
    MessageError,
    Obs,
    Scene,
    SnapshotMsg,
    WorldInfo,
    WorldState,
)
from bus.session import make_config

OBS = Obs(12, 1, 3, (2, 1, 0, 7, 1, 0), 1.0, False, False)
INFO = WorldInfo(
    run="r",
    world="grid",
    spec={"run": {"name": "r"}},
    spec_digest="abc",
    agents=(0, 1),
    observation_space={"low": [1, 1, 0], "high": [8, 7, 2]},
    action_space={"n": 5, "names": ["left", "right", "down", "up", "stand"]},
    episodes=10,
    max_steps=500,
)
GRID_FRAME = {"cells": [[2, 1], [7, 1]], "grasps": [0, 0], "target": [4, 4]}
EXAMPLES = [
    OBS,
    Act(12, 3),
    Act(13, None),
    WorldState(12, 1, 3, "grid", (2, 1, 0, 7, 1, 0), (0.0, 1.0), False, True, GRID_FRAME),
    EpisodeEnd(1, 40, (11.0, 11.0), True, 99, False),
    SnapshotMsg(0, 10, 1, b"\x00\x01"),
    INFO,
    Scene("r", "grid", (0, 1), {"low": [1, 1, 0], "high": [8, 7, 2]}, {"kind": "grid"}),
]


def test_keys_are_exactly_the_contract():
    k = Keys("demo")
    assert k.obs(1) == "wolfpack/demo/agent/1/obs"
    assert k.act(0) == "wolfpack/demo/agent/0/act"
    assert k.snapshot(3) == "wolfpack/demo/agent/3/snapshot"
    assert k.world_state == "wolfpack/demo/world/state"
    assert k.world_episode == "wolfpack/demo/world/episode"
    assert k.world_info == "wolfpack/demo/world/info"
    assert k.world_scene == "wolfpack/demo/world/scene"
    assert k.alive("agent", 2) == "wolfpack/demo/alive/agent/2"
    assert k.approximator_act == "wolfpack/demo/approximator/act"
    assert k.all_acts == "wolfpack/demo/agent/*/act"
    assert Keys.alive_parts("wolfpack/demo/alive/world/0") == ("world", "0")


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "a b", "x" * 65, "-a"])
def test_run_names_that_would_break_keys_are_refused(bad):
    with pytest.raises(ValueError, match="run name"):
        Keys(bad)


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.kind)
def test_round_trip(msg):
    data = msg.encode()
    body = msgpack.unpackb(data)
    assert body["v"] == type(msg).schema_version and body["kind"] == msg.kind
    assert type(msg).schema_version == (2 if msg.kind == "state" else SCHEMA_VERSION)
    assert type(msg).decode(data) == msg


def reason(cls, payload):
    with pytest.raises(MessageError) as e:
        cls.decode(payload)
    return e.value.reason


def body(**changes):
    b = msgpack.unpackb(OBS.encode())
    b.update(changes)
    return msgpack.packb({k: v for k, v in b.items() if v is not ...})


def test_each_check_has_its_reason():
    assert reason(Obs, b"\xc1garbage") == "malformed"
    assert reason(Obs, msgpack.packb([1, 2])) == "malformed"
    assert reason(Obs, b"x" * (Obs.max_bytes + 1)) == "oversized"
    assert reason(Obs, body(v=2)) == "version"
    assert reason(Obs, body(v=...)) == "version"
    assert reason(Obs, body(kind="act")) == "kind"
    assert reason(Obs, body(tick=...)) == "field"
    assert reason(Obs, body(tick="7")) == "field"
    assert reason(Obs, body(tick=-1)) == "range"
    assert reason(Obs, body(tick=True)) == "field"
    assert reason(Obs, body(reward=float("nan"))) == "range"
    assert reason(Obs, body(observation=[1, 2.5])) == "field"
    assert reason(Obs, body(observation=[2**40])) == "range"
    assert reason(Obs, body(terminated=1)) == "field"
    assert reason(Act, Obs.decode(OBS.encode()).encode()) == "kind"


def test_state_is_version_2_and_old_peers_get_clear_errors():
    new = EXAMPLES[3].encode()
    # a client built for version 1 (the grid-only state with `target`) is sent version 2
    old_client = type("OldState", (WorldState,), {"schema_version": 1, "retired": {}})
    with pytest.raises(MessageError, match="schema version 2, this build speaks 1") as e:
        old_client.decode(new)
    assert e.value.reason == "version"
    # this build refuses a version-1 state and says what changed
    v1 = {"v": 1, "kind": "state", "tick": 0, "episode": 0, "step": 0, "target": [4, 4],
          "observation": [2, 1, 0, 7, 1, 0], "rewards": [0.0, 0.0], "terminated": False,
          "truncated": False}  # fmt: skip
    with pytest.raises(MessageError, match="version 1 was the grid-only state") as e:
        WorldState.decode(msgpack.packb(v1))
    assert e.value.reason == "version"
    assert reason(WorldState, msgpack.packb({**msgpack.unpackb(new), "frame": [1]})) == "field"


def test_unknown_fields_are_ignored_for_forward_compatibility():
    assert Obs.decode(body(extra={"new": 1})) == OBS


def test_actions_are_checked_against_the_action_space():
    assert Act.decode_for(Act(1, 4).encode(), 5).action == 4
    with pytest.raises(MessageError, match=r"outside 0\.\.4") as e:
        Act.decode_for(Act(1, 5).encode(), 5)
    assert e.value.reason == "range"
    assert reason(Act, msgpack.packb({"v": 1, "kind": "act", "tick": 1, "action": -3})) == "range"


def test_encoding_refuses_oversized_messages():
    with pytest.raises(MessageError) as e:
        Obs(0, 0, 0, (2**30,) * 4096, 0.0, False, False).encode()
    assert e.value.reason == "oversized"


def test_world_info_validates_spaces():
    b = msgpack.unpackb(INFO.encode())
    b["observation_space"] = {"low": [1, 5], "high": [8, 2]}
    assert reason(WorldInfo, msgpack.packb(b)) == "range"
    b["observation_space"] = {"low": [1], "high": [8, 2]}
    assert reason(WorldInfo, msgpack.packb(b)) == "range"
    b = msgpack.unpackb(INFO.encode())
    b["agents"] = [0, 0]
    assert reason(WorldInfo, msgpack.packb(b)) == "range"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_only_ever_raise_message_error(data):
    for cls in ALL_MESSAGES:
        with contextlib.suppress(MessageError):
            cls.decode(data)


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(
            [
                "v",
                "kind",
                "tick",
                "action",
                "observation",
                "episode",
                "step",
                "reward",
                "terminated",
                "truncated",
                "data",
                "agents",
            ]
        ),
        json_like,
    )
)
def test_random_maps_only_ever_raise_message_error(d):
    d.setdefault("v", 1)
    payload = msgpack.packb(d)
    for cls in ALL_MESSAGES:
        d["kind"] = cls.kind
        with contextlib.suppress(MessageError):
            cls.decode(msgpack.packb(d))
        with contextlib.suppress(MessageError):
            cls.decode(payload)


def test_drop_counter_counts_and_rate_limits_logging(caplog):
    import logging

    drops = DropCounter(logging.getLogger("t"), loud=2, every=10)
    with caplog.at_level(logging.WARNING, logger="t"):
        for _ in range(25):
            drops.drop("obs", "malformed", "x")
        drops.drop("act", "range", "y")
    assert drops.as_dict() == {"act/range": 1, "obs/malformed": 25}
    assert drops.total == 26
    assert len(caplog.records) == 2 + 2 + 1  # first two, #10 and #20, and the act drop


def test_session_config_from_flags_and_files(tmp_path):
    conf = make_config(mode="client", connect=["tcp/10.0.0.1:7447"])
    text = str(conf)
    assert "client" in text and "tcp/10.0.0.1:7447" in text
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:1"] } }')
    assert "tcp/127.0.0.1:1" in str(make_config(f))
    with pytest.raises(FileNotFoundError, match="not found"):
        make_config(tmp_path / "missing.json5")
    f.write_text("{ mode: ")
    with pytest.raises(ValueError, match=r"z\.json5"):
        make_config(f)
    with pytest.raises(ValueError, match="mode"):
        make_config(mode="server")


@settings(max_examples=500, deadline=None)
@given(
    st.fixed_dictionaries(
        {"v": st.just(1)},
        optional={
            "tick": json_like,
            "episode": json_like,
            "step": json_like,
            "reward": json_like,
            "observation": st.lists(json_like, max_size=4) | json_like,
            "terminated": json_like,
            "truncated": json_like,
            "action": json_like,
            "saved": json_like,
        },
    ),
    st.sampled_from([Obs, Act]),
)
def test_fast_paths_accept_exactly_what_the_validators_accept(d, cls):
    """Obs and Act decode on an inline fast path; the generic decoder (size, msgpack, map,
    version, kind, then every field's validator) is the reference."""
    d["kind"] = cls.kind
    payload = msgpack.packb(d)
    try:
        expected = Message.decode.__func__(cls, payload)
    except MessageError as exc:
        with pytest.raises(MessageError) as got:
            cls.decode(payload)
        assert got.value.reason == exc.reason
    else:
        assert cls.decode(payload) == expected


@pytest.mark.parametrize("msg", [OBS, Act(3, 1), Act(3, None), Act(3, 2, 40)], ids=str)
def test_fast_paths_on_valid_messages(msg):
    assert (
        type(msg).decode(msg.encode()) == msg == type(msg)._from_body(msgpack.unpackb(msg.encode()))
    )


def test_an_act_without_saved_decodes_as_none_and_a_bad_saved_is_named():
    legacy = msgpack.packb({"v": 1, "kind": "act", "tick": 7, "action": 2})
    assert Act.decode(legacy) == Act(7, 2) and Act.decode(legacy).saved is None
    assert Act.decode(Act(7, 2, 30).encode()).saved == 30
    for bad, reason in ((-1, "range"), ("30", "field"), (1.5, "field")):
        payload = msgpack.packb({"v": 1, "kind": "act", "tick": 7, "action": 2, "saved": bad})
        with pytest.raises(MessageError) as exc:
            Act.decode(payload)
        assert exc.value.reason == reason


def test_background_jobs_run_in_order_and_the_first_failure_is_kept():
    from bus.background import Background

    done, errors = [], []
    bg = Background("test", errors.append)
    for i in range(50):
        bg.submit(done.append, i)
    assert bg.flush(5.0) and done == list(range(50))

    def fail():
        raise OSError("cannot write x: Read-only file system")

    bg.submit(fail)
    bg.flush(5.0)
    assert isinstance(bg.error, OSError) and errors == [bg.error]
    with pytest.raises(OSError, match="Read-only"):
        bg.submit(done.append, 99)
    with pytest.raises(OSError, match="Read-only"):
        bg.close(5.0)
    assert done == list(range(50))


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 2**63 - 1),
    st.integers(0, 2**63 - 1),
    st.integers(0, 2**40),
    st.lists(st.integers(-(2**31), 2**31 - 1), min_size=1, max_size=20).map(tuple),
    st.floats(allow_nan=False, allow_infinity=False) | st.integers(-5, 5).map(float),
    st.booleans(),
    st.booleans(),
    st.none() | st.integers(0, 65535),
    st.none() | st.integers(0, 2**63 - 1),
)
def test_hot_path_packers_give_the_bytes_of_encode(tick, ep, step, obs, r, term, trunc, a, saved):
    assert (
        Obs.pack(tick, ep, step, obs, r, term, trunc)
        == Obs(tick, ep, step, obs, r, term, trunc).encode()
    )
    assert Act.pack(tick, a, saved) == Act(tick, a, saved).encode()
