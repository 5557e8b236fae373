"""`services.common.discovery`: when a client tool looks for the running `pf up` by itself, and what it
sets when it finds one (a real listening socket stands in for the router)."""

from __future__ import annotations

import argparse
import socket

import pytest

from services.common.discovery import NoSystem, join_running_system, transport_given


def ns(**kw) -> argparse.Namespace:
    base = {"mode": None, "connect": None, "listen": None, "credentials": None, "identity": None, "config": None}
    return argparse.Namespace(**{**base, **kw})


def test_flags_env_or_a_config_file_name_the_transport(tmp_path):
    assert not transport_given(ns(), environ={})
    assert not transport_given(ns(credentials="x"), environ={})  # a folder alone: which pf up to look for
    assert transport_given(ns(connect=["tcp/127.0.0.1:1"]), environ={})
    assert transport_given(ns(listen=["tcp/127.0.0.1:1"]), environ={})
    assert transport_given(ns(mode="client"), environ={})
    assert transport_given(ns(), environ={"PF_CONNECT": '["tcp/127.0.0.1:1"]'})
    cfg = tmp_path / "s.yaml"
    cfg.write_text("connect: [tcp/127.0.0.1:1]\n")
    assert transport_given(ns(config=str(cfg)), environ={})
    cfg.write_text("log_level: DEBUG\n")
    assert not transport_given(ns(config=str(cfg)), environ={})


def test_a_running_system_is_joined_as_the_identity_asked(tmp_path):
    creds = tmp_path / "credentials"
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        endpoint = f"tcp/127.0.0.1:{server.getsockname()[1]}"
        (tmp_path / "endpoint").write_text(endpoint + "\n")
        args = ns(credentials=str(creds))
        line = join_running_system(args, "record", "viewer", environ={})
        assert (args.mode, args.connect, args.credentials, args.identity) == ("client", [endpoint], str(creds), "viewer")
        assert line.startswith(f"pf record: joining the running `pf up` at {endpoint} as viewer")
        mine = ns(credentials=str(creds), identity="operator")
        join_running_system(mine, "record", "viewer", environ={})
        assert mine.identity == "operator"  # an identity given stays
    assert join_running_system(ns(listen=["tcp/127.0.0.1:0"]), "record", environ={}) is None


def test_no_system_is_an_error_naming_what_to_do(tmp_path):
    with pytest.raises(NoSystem, match="no `pf up` runs.*--connect ENDPOINT"):
        join_running_system(ns(credentials=str(tmp_path / "credentials")), "record", environ={})
    (tmp_path / "endpoint").write_text("tcp/127.0.0.1:1\n")  # left by a killed pf up
    with pytest.raises(NoSystem, match="where nothing listens"):
        join_running_system(ns(credentials=str(tmp_path / "credentials")), "record", environ={})
