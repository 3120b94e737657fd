"""tools/replay_episode.py: seeds and scenes parsed, and the replay shows an occluded start
(Block seed 106 without ``clear_start``: the finding it was written for)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from agents.evaluation import EvalConfig

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("replay_episode", ROOT / "tools" / "replay_episode.py")
replay_episode = importlib.util.module_from_spec(spec)
spec.loader.exec_module(replay_episode)


def test_seed_lists_and_ranges_parse_and_bad_ones_are_named():
    assert replay_episode.parse_seeds("3,5-7") == [3, 5, 6, 7]
    assert replay_episode.parse_seeds("106") == [106]
    for bad in ("x", "3-", "-2", "1,,2"):
        with pytest.raises(ValueError, match="bad seed"):
            replay_episode.parse_seeds(bad)


def test_scene_short_names_resolve_and_bad_ones_are_named():
    assert replay_episode.scene_id("v0") == "OcclusionIBVS-v0"
    assert replay_episode.scene_id("block") == "OcclusionIBVS-Block-v0"
    assert replay_episode.scene_id("OcclusionIBVS-Pass-v0") == "OcclusionIBVS-Pass-v0"
    with pytest.raises(ValueError, match="unknown scene 'Nope'"):
        replay_episode.scene_id("Nope")


@pytest.mark.parametrize("clear_start", [False, True])
def test_replay_sees_block_seed_106_start_occluded_only_without_clear_start(clear_start):
    cfg = EvalConfig(episodes=1, seed=106, controller="ibvs", shield="prcbc_robust", env_id="OcclusionIBVS-Block-v0",
                     max_steps=3, env_overrides={"clear_start": clear_start})
    steps = replay_episode.replay(cfg, 106)
    assert len(steps) == 3
    # Dis before the first step is the reset state's: inside the sphere's disc only when the
    # occluded draw is kept
    assert (steps[0]["dis_before_px"] < 0) == (not clear_start), steps[0]
    assert all(k in steps[0] for k in ("occluded", "feasible", "true_cert_margin", "sigma_min", "failure"))
