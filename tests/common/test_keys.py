import pytest

from services.common import keys


def test_builders_produce_spec_keys():
    assert keys.particles("lab") == "pf/particles/lab"
    assert keys.camera_stereo("zed") == "pf/camera/zed/stereo"
    assert keys.worldmodel_rollout("pf-box") == "pf/worldmodel/pf-box/rollout"
    assert keys.worldmodel_info("pf_box") == "pf/worldmodel/pf_box/info"
    assert keys.planner_goal("s") == "pf/planner/s/goal"
    assert keys.planner_plan("s") == "pf/planner/s/plan"
    assert keys.robot_state("left") == "pf/robot/left/state"
    assert keys.robot_command("left") == "pf/robot/left/command"
    assert keys.robot_estop("left") == "pf/robot/left/estop"
    assert keys.sim_control("s") == "pf/sim/s/control"
    assert keys.sim_robot("s", "right") == "pf/sim/s/robot/right"
    assert keys.alive("planner", "host-1") == "pf/alive/planner/host-1"
    assert keys.PARTICLES_ALL == "pf/particles/**"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a b", "$x", "é", "lab*", None, 3])
def test_builders_reject_anything_but_one_chunk(bad):
    with pytest.raises(keys.InvalidKey):
        keys.particles(bad)
    with pytest.raises(keys.InvalidKey):
        keys.sim_robot("ok", bad)
