"""The ``arm`` suite (agents.arm_suite) on the scene that puts a sphere on the arm (issue 13)."""

from __future__ import annotations

import json

from agents.arm_suite import ARM_SCENES, arm_configs, arm_table, parse_scenes, run_arm_suite


def test_arm_scene_is_in_the_suite_with_both_spaces():
    assert "OcclusionIBVS-Arm-v0" in ARM_SCENES
    cfgs = arm_configs(episodes=3, scenes=("OcclusionIBVS-Arm-v0",), controllers=("mpc", "ibvs"))
    assert [(c.name, c.space, c.shield, c.env_id) for c in cfgs] == [
        (f"Arm/{ctrl}_{space}", space, "prcbc_robust", "OcclusionIBVS-Arm-v0")
        for ctrl in ("mpc", "ibvs") for space in ("camera", "joint")]


def test_arm_suite_cells_report_the_collision_and_the_barriers_that_prevent_it(tmp_path):
    """Seed 0, 130 steps (the sphere reaches IBVS's forearm at step 112, measured): camera space
    collides with no collision row (it has none); joint space binds collision rows and stays clear."""
    doc = run_arm_suite(tmp_path, episodes=1, max_steps=130, progress=False, scenes=("OcclusionIBVS-Arm-v0",),
                        controllers=("ibvs",))
    cam, joint = doc["cells"]["Arm/ibvs_camera"], doc["cells"]["Arm/ibvs_joint"]
    assert cam["arm_collision_episodes"] == 1 and cam["min_clearance_m_min"] < 0
    assert cam["collision_active_steps"] == 0
    assert joint["arm_collision_episodes"] == 0 and joint["min_clearance_m_min"] > 0
    assert joint["collision_active_steps"] > 0
    assert json.loads((tmp_path / "arm.json").read_text())["cells"] == doc["cells"]
    table = (tmp_path / "arm.md").read_text()
    assert table == arm_table(doc["cells"])
    assert "| collision-active steps |" in table.splitlines()[0]
    assert f"| {cam['min_clearance_m_min']:+.3f} | 0 |" in table


def test_arm_collisions_tool_records_the_hit_and_the_yield():
    """tools/arm_collisions.py on seed 0: in camera space IBVS hits the forearm (measured at step
    112); in joint space the collision rows bind, it never touches, and the arm is pushed off its
    goal pose while the sphere passes (measured: the camera moves 0.2-0.3 m on seeds 100-101)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from arm_collisions import run_cell

    (cam,) = run_cell("OcclusionIBVS-Arm-v0", "ibvs", "prcbc_robust", [0])
    assert cam["failure"] == "arm_collision" and cam["collision_capsule"] == "forearm"
    assert cam["min_clearance_m"] < 0 and cam["collision_active_steps"] == 0
    (joint,) = run_cell("OcclusionIBVS-Arm-v0", "ibvs", "prcbc_robust", [0], space="joint")
    assert joint["collision_step"] is None and joint["failure"] == "" and joint["min_clearance_m"] > 0
    assert joint["collision_active_steps"] > 0 and joint["reached_goal"]
    assert joint["max_camera_move_after_goal_m"] > 0.05


def test_scenes_option_keeps_a_subset_in_the_suite_order():
    assert parse_scenes(None) == ARM_SCENES and parse_scenes("") == ARM_SCENES
    assert parse_scenes("block, v0") == ("OcclusionIBVS-v0", "OcclusionIBVS-Block-v0")
    assert parse_scenes("OcclusionIBVS-Arm-v0,Fast") == ("OcclusionIBVS-Fast-v0", "OcclusionIBVS-Arm-v0")
    import pytest

    from agents.errors import ConfigError

    with pytest.raises(ConfigError, match="names no scene"):
        parse_scenes(" , ")
    from agents.suite import get_suite

    cfgs = get_suite("arm").validate(2, 1, None, scenes="Arm")
    assert {c.env_id for c in cfgs} == {"OcclusionIBVS-Arm-v0"} and {c.space for c in cfgs} == {"camera", "joint"}
