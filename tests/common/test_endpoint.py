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


def test_a_second_pf_up_that_stops_gives_the_file_back_to_the_first(tmp_path):
    """Issue 40: with two `pf up` in one checkout, the second's stop removed the file while the first
    still ran. Now the file names the first again (its router still answers)."""
    import socket

    path = tmp_path / "endpoint"
    with socket.socket() as first_router:
        first_router.bind(("127.0.0.1", 0))
        first_router.listen(1)
        first = f"tcp/127.0.0.1:{first_router.getsockname()[1]}"
        with published(path, first):
            with published(path, f"tcp/127.0.0.1:{free_port()}"):
                assert path.read_text().strip() != first  # the newer while both run
            assert path.read_text() == first + "\n"  # the second stopped: the first is named again
            assert running_endpoint(tmp_path / "credentials") == first
        assert not path.exists()


def test_the_api_token_file_is_made_once_private_and_read_back(tmp_path):
    from services.common.endpoint import api_token_file, ensure_api_token, read_api_token

    creds = tmp_path / "credentials"
    assert read_api_token(creds) == ""
    token, path = ensure_api_token(creds)
    assert path == api_token_file(creds) == tmp_path / "api-token"
    assert len(token) >= 32 and path.stat().st_mode & 0o777 == 0o600
    assert ensure_api_token(creds) == (token, path) and read_api_token(creds) == token
