import subprocess

from tests.conftest import REPO, pf_command


def test_pf_help_lists_subcommands():
    out = subprocess.run(pf_command("--help"), cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert "bus" in out.stdout


def test_pf_bus_check_round_trips_everything():
    out = subprocess.run(pf_command("bus", "check", "--rounds", "3"), cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "all message types round-tripped" in out.stdout
    for name in ("ParticleSnapshot", "RolloutRequest", "RobotCommand", "StereoFrame"):
        assert f"{name} " in out.stdout


def test_pf_bus_check_fails_when_nothing_answers():
    from tests.conftest import free_port

    out = subprocess.run(pf_command("bus", "check", "--connect", f"tcp/127.0.0.1:{free_port()}"),
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1
    assert "no `pf bus echo` reachable" in out.stdout
