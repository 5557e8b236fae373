"""services.launcher.up.operator_bus, the bus of `pf collect` and `pf calibrate`: a running system's router
logged in as operator, or a system of the tool's own with its services' log in a file; a system that does
not come up is a SystemNotReady (a ConnectionError, as the tools catch it). Real processes: test_collect.py,
test_calibrate.py."""

from __future__ import annotations

import contextlib

import pytest

from services.common.endpoint import DEFAULT_CREDENTIALS, credentials_path
from services.launcher import up
from services.launcher.system import SystemOptions


def test_with_connect_it_logs_in_to_that_router_as_operator(monkeypatch, tmp_path):
    opened = []

    @contextlib.contextmanager
    def fake_open(settings, name):
        opened.append((settings, name))
        yield "bus"

    monkeypatch.setattr(up.Bus, "open", fake_open)
    monkeypatch.setattr(up, "running_system", lambda *a, **k: pytest.fail("started a system of its own"))
    with up.operator_bus("collect", "tcp/127.0.0.1:7447", "creds", SystemOptions(), 5.0, tmp_path / "log") as bus:
        assert bus == "bus"
    (settings, name), = opened
    assert name == "collect" and settings.mode == "client" and settings.connect == ["tcp/127.0.0.1:7447"]
    assert settings.identity == "operator" and settings.credentials == str(credentials_path("creds"))
    assert not (tmp_path / "log").exists()


@pytest.mark.parametrize("ready", [True, False])
def test_without_it_starts_its_own_system_logging_into_the_file(monkeypatch, tmp_path, ready):
    started = []

    @contextlib.contextmanager
    def fake_system(opts, ready_timeout, out=None):
        started.append((opts, ready_timeout))
        out.write("services' output\n")
        yield "supervisor", "bus", ready

    monkeypatch.setattr(up, "running_system", fake_system)
    log = tmp_path / "out" / "services.log"
    log.parent.mkdir()
    log.write_text("an earlier run\n")
    with contextlib.ExitStack() as stack:
        if not ready:
            stack.enter_context(pytest.raises(up.SystemNotReady, match=f"did not come up; see {log}"))
        with up.operator_bus("collect", None, "", SystemOptions(task="box_pushing"), 7.0, log) as bus:
            assert bus == "bus"
    (opts, timeout), = started
    assert opts.credentials == DEFAULT_CREDENTIALS and timeout == 7.0
    assert log.read_text() == "an earlier run\nservices' output\n"  # appended: a resumed collect keeps its log
    assert issubclass(up.SystemNotReady, ConnectionError)


def test_its_own_system_takes_the_given_credentials_and_makes_the_log_folder(monkeypatch, tmp_path):
    @contextlib.contextmanager
    def fake_system(opts, ready_timeout, out=None):
        assert opts.credentials == "mine"
        yield "supervisor", "bus", True

    monkeypatch.setattr(up, "running_system", fake_system)
    log = tmp_path / "new" / "cal.services.log"
    (tmp_path / "new").mkdir()
    log.write_text("old\n")
    with up.operator_bus("calibrate", None, "mine", SystemOptions(), 1.0, log, "w"):
        pass
    assert log.read_text() == ""
    with up.operator_bus("calibrate", None, "mine", SystemOptions(), 1.0, tmp_path / "a" / "b.log", "w"):
        pass
    assert (tmp_path / "a" / "b.log").exists()
