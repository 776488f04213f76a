"""world/history without a network: the bounded store and the ``history`` message; and the
``states`` batches of world/states."""

import msgpack
import pytest

from bus.messages import (
    HISTORY_PAGE,
    STATE_BATCH,
    EpisodeEnd,
    History,
    MessageError,
    StateBatch,
    WorldState,
)
from world.history import EpisodeHistory


def episode(e: int, final: bool = False) -> EpisodeEnd:
    return EpisodeEnd(e, 20 + e % 7, (1.0 + e, 11.0), e % 3 != 0, 25 * e + 24, final)


def filled(n: int, limit: int) -> EpisodeHistory:
    h = EpisodeHistory(limit)
    for e in range(n):
        h.append(e, episode(e).encode())
    return h


def reply(h: EpisodeHistory, since: int, size: int = HISTORY_PAGE) -> History:
    first, records, oldest, finished = h.page(since, size)
    payload = History.pack(
        agents=[0, 1], episodes=10_000, finished=finished, tick=9999, retained_from=oldest,
        first=first, records=records,
    )  # fmt: skip
    return History.decode(payload)


def test_pages_hold_the_published_messages_in_order():
    h = filled(2500, limit=10_000)
    got, since = [], 0
    while True:
        r = reply(h, since)
        got += r.records
        since = r.first + len(r.records)
        if since >= r.finished:
            break
    assert got == [episode(e) for e in range(2500)]
    assert len(reply(h, 0).records) == HISTORY_PAGE and reply(h, 0).retained_from == 0
    assert reply(h, 2400).records == tuple(episode(e) for e in range(2400, 2500))
    beyond = reply(h, 9000)  # nothing yet from there: an empty page, not an error
    assert beyond.records == () and beyond.first == 2500 == beyond.finished


def test_the_bound_forgets_the_oldest_and_says_so():
    h = filled(1000, limit=100)
    r = reply(h, 0)
    assert r.finished == 1000 and r.retained_from == 900 and r.first == 900
    assert r.records == tuple(episode(e) for e in range(900, 1000))
    assert h.finished == 1000
    # trimming happens in chunks, but what is answered never exceeds the bound
    for n in range(1000, 1200):
        h.append(n, episode(n).encode())
        first, records, oldest, finished = h.page(0, HISTORY_PAGE)
        assert finished - oldest == 100 and len(records) == 100 and first == oldest
    assert len(h._records) <= 125


def test_episodes_must_come_in_order():
    h = filled(3, limit=10)
    with pytest.raises(ValueError, match="expected 3"):
        h.append(5, episode(5).encode())
    with pytest.raises(ValueError):
        EpisodeHistory(0)


def reason(payload: bytes, cls=History) -> str:
    with pytest.raises(MessageError) as e:
        cls.decode(payload)
    return e.value.reason


def test_bad_history_replies_are_refused_with_a_reason():
    good = msgpack.unpackb(reply(filled(3, 10), 0).encode())

    def with_(**changes):
        b = dict(good, **changes)
        return msgpack.packb(b)

    assert History.decode(with_()).records[2] == episode(2)
    assert reason(with_(v=2)) == "version"
    assert reason(with_(records="x")) == "field"
    assert reason(with_(records=[1, 2])) == "field"
    bad_kind = dict(good["records"][0], kind="obs")
    assert reason(with_(records=[bad_kind])) == "kind"
    bad_version = dict(good["records"][0], v=7)
    assert reason(with_(records=[bad_version])) == "version"
    assert reason(with_(records=[good["records"][0], good["records"][2]])) == "range"
    assert reason(with_(first=1)) == "range"  # records[0] is episode 0
    assert reason(with_(finished=2)) == "range"  # three records but two finished
    assert reason(with_(finished=10_001)) == "range"  # more than the run has
    assert reason(with_(agents=[0, 0])) == "range"
    too_many = [good["records"][0]] * (HISTORY_PAGE + 1)
    assert reason(with_(records=too_many)) in ("field", "malformed")


def test_the_message_round_trips_from_objects_too():
    msg = History((0, 1), 10, 2, 77, 0, 0, (episode(0), episode(1)))
    assert History.decode(msg.encode()) == msg
    with pytest.raises(ValueError):
        History((0,), 10, 2, 77, 0, 1, (episode(0),))


def test_a_rollback_truncates_and_a_resume_starts_where_the_run_does():
    h = filled(30, limit=100)
    h.truncate(20)  # rolled back to the checkpoint after episode 20
    assert h.finished == 20
    h.append(20, episode(20).encode())
    assert reply(h, 18).records == (episode(18), episode(19), episode(20))
    fresh = EpisodeHistory(100)
    fresh.truncate(40)  # a world resumed at episode 40 knows nothing before it
    fresh.append(40, episode(40).encode())
    r = reply(fresh, 0)
    assert (r.retained_from, r.first, r.finished) == (40, 40, 41) and r.records == (episode(40),)


def test_state_batches_carry_the_states_and_refuse_bad_ones():
    frame = {"cells": [[2, 1], [7, 1]], "grasps": [0, 0], "target": [4, 4]}
    states = [WorldState(t, 0, t, "grid", (2, 1, 0, 7, 1, 0), (0.0, 0.0), False, False, frame)
              for t in range(3)]  # fmt: skip
    batch = StateBatch.decode(StateBatch.pack([s.encode() for s in states]))
    assert batch.records == tuple(states) and StateBatch.decode(batch.encode()) == batch
    one = msgpack.unpackb(states[0].encode())

    def packed(*items):
        return msgpack.packb({"v": 1, "kind": "states", "records": list(items)})

    assert reason(packed(), StateBatch) == "field"  # empty
    assert reason(packed(dict(one, v=1)), StateBatch) == "version"  # a retired state version
    assert reason(packed(dict(one, kind="obs")), StateBatch) == "kind"
    assert reason(packed(dict(one, tick=-1)), StateBatch) == "range"
    with pytest.raises(MessageError):
        StateBatch.pack([states[0].encode()] * (STATE_BATCH + 1))
