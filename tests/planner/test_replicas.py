"""services/planner/replicas.py: which world-model replica the planner's next rollout goes to.

The first tests hold ``ReplicaSet`` to its rules on a bus whose answers the test sets and a clock it
turns (discovery trusted for ``rediscover`` seconds, a failed replica out for ``cooldown`` seconds,
rotation over the healthy ones). The last runs real Zenoh sessions: two replicas behind a router
on loopback, one of which closes; the planner's set stops picking it.
"""

from __future__ import annotations

import contextlib

import pytest

from services.common.bus import Bus
from services.common.messages import Stats
from services.common.settings import ServiceSettings
from services.planner.replicas import ReplicaSet
from tests.conftest import wait_until

INFO = "pf/worldmodel/tiny/info"
A, B, C = "a" * 32, "b" * 32, "c" * 32  # Zenoh ids


class Answers:
    """A bus whose ``repliers`` answer is what the test set last; it counts the questions."""

    def __init__(self, *zids: str) -> None:
        self.zids = list(zids)
        self.asked = 0

    def repliers(self, key: str, timeout: float = 1.0) -> list[str]:
        assert key == INFO
        self.asked += 1
        return sorted(self.zids)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _set(*zids: str, rediscover: float = 5.0, cooldown: float = 5.0) -> tuple[ReplicaSet, Answers, Clock]:
    bus, clock = Answers(*zids), Clock()
    return ReplicaSet(bus, INFO, rediscover=rediscover, cooldown=cooldown, clock=clock), bus, clock


def test_a_failed_replica_is_skipped_for_its_cooldown_then_picked_again():
    replicas, _, clock = _set(A, B)
    replicas.failed(A)
    assert [replicas.pick(1) for _ in range(4)] == [[B]] * 4
    assert replicas.benched() == {A}
    clock.now += 5.1
    assert replicas.benched() == set()
    assert sorted(replicas.pick(1)[0] for _ in range(2)) == [A, B]


def test_picks_rotate_over_the_live_replicas_and_never_name_one_twice():
    replicas, _, _ = _set(A, B, C)
    assert [replicas.pick(1)[0] for _ in range(6)] == [A, B, C, A, B, C]
    two = replicas.pick(2)
    assert len(set(two)) == 2
    assert sorted(replicas.pick(5)) == [A, B, C]  # no more than there are
    assert replicas.pick(1, avoid=(A, B)) == [C]  # a retry goes elsewhere
    assert replicas.pick(1, avoid=(A, B, C)) == []


def test_a_replica_that_stops_answering_is_gone_after_the_next_discovery():
    replicas, bus, clock = _set(A, B)
    assert replicas.healthy() == [A, B]
    bus.zids = [B]  # A died
    assert replicas.healthy() == [A, B]  # the list is trusted for `rediscover` seconds ...
    clock.now += 5.1
    assert replicas.healthy() == [B]  # ... then asked again
    assert [replicas.pick(1) for _ in range(3)] == [[B]] * 3


def test_a_failure_asks_again_at_once_and_no_replica_leaves_the_choice_to_zenoh():
    replicas, bus, _ = _set(A, B)
    replicas.known()
    replicas.known()
    assert bus.asked == 1
    bus.zids = []
    replicas.failed(B)
    assert replicas.known() == [] and bus.asked == 2
    assert replicas.pick(2) == []


def test_counters_name_each_server_by_its_zid_prefix():
    replicas, _, _ = _set(A, B)
    replicas.known()
    for zid in (A, A, B):
        replicas.record(zid)
    assert replicas.counters() == {f"served.{A[:8]}": 2, f"served.{B[:8]}": 1, "replicas_known": 2}


@pytest.mark.parametrize("field,value", [("rediscover", 0.0), ("rediscover", float("nan")), ("cooldown", -1.0)])
def test_bad_timings_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"ReplicaSet.{field}"):
        ReplicaSet(Answers(), INFO, **{field: value})


def _client(endpoint: str) -> ServiceSettings:
    return ServiceSettings(mode="client", connect=[endpoint], multicast_scouting=False)


def test_on_real_zenoh_the_set_finds_both_replicas_and_drops_the_one_that_closed(endpoint):
    """Two sessions serve the info key as replicas, behind a router on loopback; the planner's set
    finds both, then, after one closes, picks only the other."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(Bus.open(ServiceSettings(mode="router", listen=[endpoint], multicast_scouting=False),
                                     "router"))
        live = stack.enter_context(Bus.open(_client(endpoint), "worldmodel", "rep-live"))
        dying_session = stack.enter_context(contextlib.ExitStack())  # closed in the middle of the test
        dying = dying_session.enter_context(Bus.open(_client(endpoint), "worldmodel", "rep-dying"))
        for bus in (live, dying):
            bus.queryable(INFO, None, lambda _req, _key, bus=bus: Stats(service="worldmodel", instance=bus.instance),
                          replicated=True)
        planner = stack.enter_context(Bus.open(_client(endpoint), "planner", "test"))
        replicas = ReplicaSet(planner, INFO, rediscover=60.0, cooldown=60.0)
        assert wait_until(lambda: len(replicas.refresh()) == 2, 10.0), replicas.known()
        assert sorted(replicas.pick(2)) == sorted([live.zid, dying.zid])
        dead = dying.zid
        dying_session.close()
        replicas.failed(dead)  # its query went unanswered
        assert wait_until(lambda: replicas.refresh() == [live.zid], 10.0), replicas.known()
        assert [replicas.pick(1) for _ in range(3)] == [[live.zid]] * 3
