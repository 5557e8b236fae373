import argparse

import pytest

from services.common.settings import ServiceSettings, add_settings_arguments, is_loopback, settings_from_args


class DemoSettings(ServiceSettings):
    rate_hz: float = 10.0
    arms: list[str] = ["left"]
    dry_run: bool = False


def parse(argv):
    parser = argparse.ArgumentParser()
    add_settings_arguments(parser, DemoSettings)
    return settings_from_args(DemoSettings, parser.parse_args(argv))


def test_defaults_file_env_flags_precedence(tmp_path, monkeypatch):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("rate_hz: 5\narms: [a, b]\nlog-level: debug\n")
    assert parse([]).rate_hz == 10.0
    s = parse(["--config", str(cfg)])
    assert s.rate_hz == 5 and s.arms == ["a", "b"] and s.log_level == "DEBUG"
    monkeypatch.setenv("PF_RATE_HZ", "7")
    assert parse(["--config", str(cfg)]).rate_hz == 7
    s = parse(["--config", str(cfg), "--rate-hz", "9", "--dry-run", "--arms", "x"])
    assert s.rate_hz == 9 and s.dry_run and s.arms == ["x"]


def test_toml_file_and_env_config_path(tmp_path, monkeypatch):
    cfg = tmp_path / "s.toml"
    cfg.write_text('mode = "client"\nconnect = ["tcp/10.0.0.1:7447"]\n')
    monkeypatch.setenv("PF_CONFIG", str(cfg))
    s = parse([])
    assert s.mode == "client" and s.connect == ["tcp/10.0.0.1:7447"]


@pytest.mark.parametrize("argv", [["--log-level", "loud"], ["--connect", "nonsense"], ["--rate-hz", "x"]])
def test_invalid_settings_fail_fast(argv):
    with pytest.raises((ValueError, SystemExit)):
        parse(argv)


def test_unknown_keys_in_file_are_refused(tmp_path):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("rate_hz: 5\nrat_hz: 6\n")
    with pytest.raises(ValueError, match="rat_hz"):
        parse(["--config", str(cfg)])


@pytest.mark.parametrize("host,loopback", [("127.0.0.1", True), ("127.0.0.53", True), ("::1", True),
                                           ("localhost", True), ("0.0.0.0", False), ("::", False),
                                           ("192.168.1.20", False), ("example.com", False), ("", False)])
def test_is_loopback_knows_the_addresses_that_only_this_machine_reaches(host, loopback):
    """What the planner's API and `pf foxglove` both ask of a bind address (a token, a warning)."""
    assert is_loopback(host) is loopback
