"""The service skeleton (`services.common.service`) over real Zenoh sessions, and that all five
services are built on it: one lifecycle, one stats helper, one naming scheme."""

from __future__ import annotations

import argparse
import queue
import threading

import pytest

from services.common import keys
from services.common.messages import Stats
from services.common.service import Service, serve
from tests.conftest import wait_routed, wait_until


class Counting(Service):
    NAME = "counting"

    def __init__(self, bus, stats_period=0.05, fail_reports=0):
        super().__init__(bus, stats_period)
        self.ticks = 0
        self.fail_reports = fail_reports
        self.reports = 0
        self.closed = False

    def counters(self):
        return {"ticks": self.ticks}

    def timings(self):
        return {"tick_s": 0.001}

    def info(self):
        return {"kind": "test"}

    def report(self, stats):
        self.reports += 1
        if self.reports <= self.fail_reports:
            raise RuntimeError("report failed")

    def run(self, stop):
        while not stop.wait(0.01):
            self.ticks += 1

    def close(self):
        self.closed = True


def test_stats_are_served_published_and_name_faults_one_way(bus_pair):
    server, client = bus_pair
    service = Counting(server)
    got: queue.Queue[Stats] = queue.Queue()
    client.subscribe(keys.service_stats("counting", server.instance), Stats, lambda msg, _k: got.put(msg))
    assert wait_routed(server, service.stats_key)
    service.faults.count("bad_thing", "a test fault")
    server.faults.count("bad_message:Goal", "what the bus counts")
    stop = threading.Event()
    loop = threading.Thread(target=serve, args=(service, stop), daemon=True)
    loop.start()
    try:
        published = got.get(timeout=5.0)
        assert published.service == "counting" and published.instance == server.instance
        assert published.info == {"kind": "test"} and published.timings == {"tick_s": 0.001}
        asked = client.query(service.stats_key, None, Stats, timeout=5.0)
        assert asked.counters["faults.bad_thing"] == 1 and asked.counters["faults.bad_message:Goal"] == 1
        assert wait_until(lambda: client.query(service.stats_key, None, Stats).counters["ticks"] > 3, 5.0)
        assert not [k for k in asked.counters if k.startswith(("bus.", "bus:"))]
    finally:
        stop.set()
        loop.join(5.0)
    assert not loop.is_alive() and service.closed and service.stopping.is_set()
    assert not [t for t in service._threads if t.is_alive()]


def test_a_failing_report_is_counted_and_reporting_goes_on(bus_pair):
    server, _ = bus_pair
    service = Counting(server, fail_reports=2)
    service.start()
    try:
        assert wait_until(lambda: service.reports >= 4, 5.0)
        assert service.stats().counters["faults.stats_failed:RuntimeError"] == 2
    finally:
        service.stop()


def test_stats_period_zero_only_answers_queries(bus_pair):
    server, client = bus_pair
    service = Counting(server, stats_period=0)
    service.start()
    try:
        assert wait_routed(client, service.stats_key, query=True)
        assert client.query(service.stats_key, None, Stats).service == "counting"
        assert service.reports == 0 and not service._threads
    finally:
        service.stop()


def test_a_service_without_a_name_is_refused(bus_pair):
    class Nameless(Service):
        pass

    with pytest.raises(TypeError, match="NAME"):
        Nameless(bus_pair[0])


SERVICES = {  # command -> (the Service class of its process, its name on the bus)
    "sim": ("services.sim.service", "SimService", "sim"),
    "perception": ("services.perception.service", "PerceptionService", "perception"),
    "worldmodel": ("services.worldmodel.service", "RolloutService", "worldmodel"),
    "robot-bridge": ("services.robot_bridge.service", "Bridge", "robot_bridge"),
    "planner": ("services.planner.service", "PlannerService", "planner"),
}


@pytest.mark.parametrize("command", sorted(SERVICES))
def test_every_service_is_built_on_the_skeleton(command):
    import importlib
    import inspect

    from services.cli import build_parser

    module_name, class_name, bus_name = SERVICES[command]
    module = importlib.import_module(module_name)
    cls = getattr(module, class_name)
    assert issubclass(cls, Service) and cls.NAME == bus_name
    assert "serve(" in inspect.getsource(module.main)  # the one lifecycle: start, run, stop, close
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    func = sub.choices[command].get_default("func")
    assert func.__qualname__ == "add_service_command.<locals>.run"  # registered the one way
    assert "--stats-period" in sub.choices[command].format_help()


def test_an_essential_thread_that_ends_withdraws_the_token_and_serve_raises_unhealthy(bus_pair):
    """Health that tells the truth: a worker the service cannot do without has ended, so its liveliness
    token goes (what `pf bus alive` and `pf up` read) and `serve` raises, for the runner to exit non-zero."""
    from services.common.service import Unhealthy

    server, client = bus_pair
    token = keys.alive("test", "server")
    assert token in client.alive()
    service = Counting(server, stats_period=0)
    worker_go = threading.Event()
    service.spawn(lambda: worker_go.wait(5.0), "worker", essential=True)
    service.spawn(lambda: None, "one-shot")  # not essential: its end is no problem
    raised: list[BaseException] = []

    def run():
        try:
            serve(service)
        except BaseException as exc:
            raised.append(exc)

    loop = threading.Thread(target=run, daemon=True)
    loop.start()
    assert service.problems() == []
    worker_go.set()  # the worker ends while the service runs
    loop.join(10.0)
    assert raised and isinstance(raised[0], Unhealthy) and "thread worker ended" in str(raised[0])
    assert wait_until(lambda: token not in client.alive(), 5.0)
    assert service.closed
