"""The wire contract without a network: keys, schemas, validation, configs."""

import contextlib

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.approximation import ActRequest, ActResult
from bus.codec import SCHEMA_VERSION, MessageError
from bus.drops import DropCounter
from bus.keys import Keys
from bus.messages import ALL_MESSAGES
from bus.run import EpisodeEnd, Scene, SnapshotMsg, StateBatch, StateColumns, WorldInfo, WorldState
from bus.session import make_config
from bus.ticks import Act, Obs

OBS = Obs(12, (1,), (3,), ((2, 1, 0, 7, 1, 0),), (1.0,), (False,), (False,))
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
    Act(12, (3,)),
    Act(13, (None,)),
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
    versions = {"state": 2, "obs": 3, "act": 3}
    assert type(msg).schema_version == versions.get(msg.kind, SCHEMA_VERSION)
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
    assert reason(Obs, body(reward=[float("nan")])) == "range"
    assert reason(Obs, body(observation=[[1, 2.5]])) == "field"
    assert reason(Obs, body(observation=[[2**40]])) == "range"
    assert reason(Obs, body(terminated=[1])) == "field"
    assert reason(Obs, body(terminated=[False, False])) == "field"  # one entry per lane
    assert reason(Obs, body(method="svm")) == "range"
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
    assert Act.decode_for(Act(1, (4,)).encode(), 5, 1).action == (4,)
    with pytest.raises(MessageError, match=r"outside 0\.\.4") as e:
        Act.decode_for(Act(1, (5,)).encode(), 5, 1)
    assert e.value.reason == "range"
    bad = msgpack.packb({"v": 3, "kind": "act", "tick": 1, "action": [-3]})
    assert reason(Act, bad) == "range"


def test_encoding_refuses_oversized_messages():
    with pytest.raises(MessageError) as e:
        Obs(0, (0,) * 64, (0,) * 64, ((2**30,) * 4096,) * 64, (0.0,) * 64, (False,) * 64,
            (False,) * 64).encode()  # fmt: skip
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


@pytest.mark.parametrize(
    "msg",
    [OBS, Act(3, (1,)), Act(3, (None,)), Act(3, (2,), 40), Act(3, (2, None), 0, 1, {"timeout": 1})],
    ids=str,
)
def test_fast_paths_on_valid_messages(msg):
    assert (
        type(msg).decode(msg.encode()) == msg == type(msg)._from_body(msgpack.unpackb(msg.encode()))
    )


def test_an_act_without_saved_decodes_as_none_and_a_bad_saved_is_named():
    bare = msgpack.packb({"v": 3, "kind": "act", "tick": 7, "action": [2]})
    assert Act.decode(bare) == Act(7, (2,)) and Act.decode(bare).saved is None
    assert Act.decode(Act(7, (2,), 30).encode()).saved == 30
    for bad, reason in ((-1, "range"), ("30", "field"), (1.5, "field")):
        payload = msgpack.packb({"v": 3, "kind": "act", "tick": 7, "action": [2], "saved": bad})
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


lane = st.tuples(
    st.none() | st.integers(0, 2**63 - 1),
    st.integers(0, 2**40),
    st.lists(st.integers(-(2**31), 2**31 - 1), min_size=1, max_size=20).map(tuple),
    st.floats(allow_nan=False, allow_infinity=False) | st.integers(-5, 5).map(float),
    st.booleans(),
    st.booleans(),
    st.none() | st.integers(0, 65535),
)


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 2**63 - 1),
    st.lists(lane, min_size=1, max_size=4),
    st.none() | st.sampled_from(["qtable", "kernel", "mlp"]),
    st.none() | st.integers(0, 2**63 - 1),
    st.none() | st.integers(1, 4),
    st.none()
    | st.dictionaries(st.sampled_from(["timeout", "no-model"]), st.integers(1, 4), min_size=1),
)
def test_hot_path_packers_give_the_bytes_of_encode(tick, lanes, method, saved, answered, failed):
    # an idle lane has no observation and does not end
    lanes = [(None, s, (), 0.0, False, False, None) if e is None else (e, s, o, r, t, u, a)
             for e, s, o, r, t, u, a in lanes]  # fmt: skip
    ep, step, obs, r, term, trunc, a = (tuple(x) for x in zip(*lanes, strict=True))
    assert (
        Obs.pack(tick, ep, step, obs, r, term, trunc, method)
        == Obs(tick, ep, step, obs, r, term, trunc, method).encode()
    )
    assert Act.pack(tick, a, saved, answered, failed) == Act(tick, a, saved, answered,
                                                             failed).encode()  # fmt: skip


grid_state = st.tuples(
    st.integers(0, 2**63 - 1),
    st.integers(0, 2**40),
    st.integers(0, 500),
    st.sampled_from(["grid", "arena"]),
    st.lists(st.integers(-(2**31), 2**31 - 1), min_size=6, max_size=6).map(tuple),
    st.lists(st.floats(allow_nan=False, allow_infinity=False), min_size=2, max_size=2).map(tuple),
    st.booleans(),
    st.booleans(),
    st.just(GRID_FRAME),
)


@settings(max_examples=200, deadline=None)
@given(grid_state)
def test_the_worlds_state_packer_gives_the_bytes_of_encode(state):
    assert WorldState.pack(*state) == WorldState(*state).encode()


STATE_KEYS = ["v", "kind", "tick", "episode", "step", "world", "observation", "rewards",
              "terminated", "truncated", "frame"]  # fmt: skip


def _batch_outcome(decode, payload):
    """("ok", the states) or ("refused", reason) of a decode of ``payload``."""
    try:
        got = decode(payload)
    except MessageError as exc:
        return "refused", exc.reason
    return "ok", got.states() if isinstance(got, StateColumns) else list(got)


@settings(max_examples=500, deadline=None)
@given(
    st.lists(grid_state, min_size=1, max_size=6),
    st.lists(
        st.tuples(
            st.integers(0, 5),
            st.sampled_from(STATE_KEYS),
            st.none()
            | json_like
            | st.just("<deleted>")
            | st.integers(2**63, 2**64 - 1)
            | st.lists(st.integers(-(2**33), 2**33) | st.floats() | st.booleans(), max_size=7),
        ),
        max_size=3,
    ),
)
def test_state_batches_as_columns_accept_and_refuse_what_decode_does(states, changes):
    """StateBatch.columns against the per-state reference (StateBatch.decode), on valid
    batches with a few fields of a few states replaced by anything (or taken out): the same
    verdict and reason, the same states."""
    records = [msgpack.unpackb(WorldState(*s).encode()) for s in states]
    for row, name, value in changes:
        rec = records[row % len(records)]
        if value == "<deleted>":
            rec.pop(name, None)
        else:
            rec[name] = value
    payload = StateBatch.pack([msgpack.packb(r) for r in records])
    reference = _batch_outcome(lambda p: StateBatch.decode(p).records, payload)
    assert _batch_outcome(StateBatch.columns, payload) == reference


def test_state_batches_as_columns_refuse_garbage_saying_why():
    good = WorldState(1, 0, 0, "grid", (2, 1, 0, 7, 1, 0), (0.0, 0.0), False, False, GRID_FRAME)
    rec = msgpack.unpackb(good.encode())
    cases = {
        b"\xc1": "malformed",
        b"x" * (StateBatch.max_bytes + 1): "oversized",
        msgpack.packb({"v": 9, "kind": "states", "records": [rec]}): "version",
        msgpack.packb({"v": 1, "kind": "state", "records": [rec]}): "kind",
        msgpack.packb({"v": 1, "kind": "states", "records": []}): "field",
        msgpack.packb({"v": 1, "kind": "states", "records": [rec] * 257}): "field",
        StateBatch.pack([msgpack.packb({**rec, "v": 1})]): "version",
        StateBatch.pack([msgpack.packb({**rec, "tick": -1})]): "range",
        StateBatch.pack([msgpack.packb({**rec, "rewards": [float("nan"), 0.0]})]): "range",
        StateBatch.pack([good.encode(), msgpack.packb({**rec, "terminated": 1})]): "field",
        StateBatch.pack([msgpack.packb({**rec, "observation": [2**31]})]): "range",
    }
    for payload, why in cases.items():
        with pytest.raises(MessageError) as exc:
            StateBatch.columns(payload)
        assert exc.value.reason == why, (payload[:40], exc.value)
    cols = StateBatch.columns(StateBatch.pack([good.encode()] * 3))
    assert isinstance(cols, StateColumns) and cols.states() == [good] * 3
    assert cols.observation.shape == (3, 6) and cols.rewards.shape == (3, 2)
    # valid states that do not make columns (two widths) come back as messages
    short = WorldState(2, 0, 1, "grid", (2, 1, 0), (0.0, 0.0), False, False, GRID_FRAME)
    both = StateBatch.columns(StateBatch.pack([good.encode(), short.encode()]))
    assert both == (good, short)


def _outcome(f):
    try:
        return f()
    except MessageError as exc:
        return exc.reason


row = st.lists(st.integers(-(2**31) - 1, 2**31) | st.booleans() | st.floats(), max_size=4)


@settings(max_examples=400, deadline=None)
@given(
    st.lists(row, max_size=4) | json_like,
    st.sampled_from(["kernel", "mlp", "svm", 3, None]),
    st.none() | st.integers(-2, 2**63) | st.booleans() | st.text(max_size=2) | st.floats(),
    st.lists(st.integers(-1, 3) | st.booleans(), max_size=3) | json_like,
    st.lists(st.floats() | st.integers(-5, 5), max_size=4) | json_like,
)
def test_act_path_decoders_accept_exactly_what_the_validators_accept(
    states, method, agent, agents, distance
):
    """act_query and act_result decode inline; they must agree with the field validators
    (same message, or the same reason) on any map."""
    query = {"v": 1, "kind": "act_query", "states": states, "method": method}
    if agent is not None:
        query["agent"] = agent
    result = {"v": 1, "kind": "act_result", "method": method, "version": 3, "agents": agents,
              "actions": states, "distance": distance}  # fmt: skip
    for cls, body in ((ActRequest, query), (ActResult, result)):
        payload = msgpack.packb(body)
        fast = _outcome(lambda cls=cls, p=payload: cls.decode(p))
        ref = _outcome(lambda cls=cls, p=payload: cls._from_body(msgpack.unpackb(p)))
        assert fast == ref, (cls.kind, body, fast, ref)


def test_an_act_query_names_its_agent_optionally():
    old = msgpack.packb({"v": 1, "kind": "act_query", "states": [[1, 2]], "method": "kernel"})
    assert ActRequest.decode(old) == ActRequest(((1, 2),), "kernel") and (
        ActRequest.decode(old).agent is None
    )
    mine = ActRequest(((1, 2),), "kernel", 1)
    assert ActRequest.decode(mine.encode()) == mine
    assert "agent" not in msgpack.unpackb(ActRequest(((1, 2),), "kernel").encode())
    for bad, reason in ((-1, "range"), ("1", "field"), (True, "field"), (1.0, "field")):
        body = {"v": 1, "kind": "act_query", "states": [[1, 2]], "method": "kernel", "agent": bad}
        with pytest.raises(MessageError) as exc:
            ActRequest.decode(msgpack.packb(body))
        assert exc.value.reason == reason and "agent" in str(exc.value)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(["kernel", "mlp"]),
    st.integers(0, 2**63 - 1),
    st.lists(st.integers(0, 2**31 - 1), min_size=1, max_size=4, unique=True),
    st.lists(st.integers(0, 70000), max_size=5),
    st.floats(0, 1e6),
)
def test_the_act_reply_packer_gives_the_bytes_of_encode(method, version, agents, actions, d):
    rows = tuple((a,) * len(agents) for a in actions)  # per state, one action per agent
    distance = (d,) * len(rows)
    msg = ActResult(method, version, tuple(agents), rows, distance)
    packed = ActResult.pack(method, version, tuple(agents), rows, distance)
    assert packed == msg.encode() and ActResult.decode(packed) == msg


def test_the_act_reply_packer_refuses_an_oversized_reply_as_encode_does():
    rows = ((70000,) * 4096,) * 64  # 5 bytes an action: about 1.3 MiB
    args = ("kernel", 1, (0,), rows, (1.5,) * 64)
    with pytest.raises(MessageError) as packed:
        ActResult.pack(*args)
    with pytest.raises(MessageError) as encoded:
        ActResult(*args).encode()
    assert packed.value.reason == encoded.value.reason == "oversized"
    assert str(packed.value) == str(encoded.value)
    assert len(ActResult.pack("kernel", 1, (0,), rows[:48], (1.5,) * 48)) < ActResult.max_bytes
