"""The endpoint file of a running `pf up` (``services.common.endpoint``), without starting one; the
real `pf up` and a tool that reads it are in tests/launcher/test_up_endpoint.py."""

from __future__ import annotations

import pytest

from services.common.endpoint import REPO, endpoint_file, published, running_endpoint
from tests.conftest import free_port


def test_the_file_lies_beside_the_credentials_folder_a_relative_one_in_the_repository(tmp_path):
    assert endpoint_file(".pf/credentials") == REPO / ".pf" / "endpoint"
    assert endpoint_file(tmp_path / "credentials") == tmp_path / "endpoint"


def test_the_file_of_a_killed_pf_up_reads_as_none_running(tmp_path):
    creds = tmp_path / "credentials"
    endpoint_file(creds).write_text(f"tcp/127.0.0.1:{free_port()}\n")  # nothing listens there
    with pytest.raises(LookupError, match="nothing listens"):
        running_endpoint(creds)


def test_a_pf_up_leaves_the_file_of_a_newer_one_in_place(tmp_path):
    path = tmp_path / "endpoint"
    with published(path, "tcp/127.0.0.1:1111"):
        assert path.read_text() == "tcp/127.0.0.1:1111\n"
        path.write_text("tcp/127.0.0.1:2222\n")  # a second `pf up` with the same credentials
    assert path.read_text() == "tcp/127.0.0.1:2222\n"
    with published(path, "tcp/127.0.0.1:3333"):
        pass
    assert not path.exists()
