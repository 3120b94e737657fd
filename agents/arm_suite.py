"""The ``arm`` suite (issue 13): the same controllers behind ``prcbc_robust`` in camera and in joint space.

``evaluate.py --suite arm --episodes N --out DIR`` runs, on each scene of :data:`ARM_SCENES`
(v0, Block, Fast, Multi, Arm; ``--scenes v0,Block`` keeps a subset), each controller of
:data:`ARM_CONTROLLERS` (MPC, IBVS, and the shipped PPO policy when ``models/ppo_prcbc.zip``
exists and the scene has the observation shapes it was trained on) behind
``PrCBCSafetyWrapper(mode="prcbc_robust")`` with its defaults, once with ``space="camera"`` (the
env in twist mode: the env's damped least squares maps the twist to joint rates and may clamp
it) and once with ``space="joint"`` (the env in ``action_space="joint_velocity"``; the shield's
own joint rates with the joint-limit, singularity and collision barriers). Each cell is an
:class:`EvalConfig` run (``DIR/<scene>/<controller>_<space>/``); the table ``DIR/arm.json`` /
``DIR/arm.md`` has per cell: episodes, held success, occlusion episodes, arm-collision episodes,
the smallest arm-sphere clearance, steps with a collision barrier binding (joint space only),
joint-limit-hit steps, steps with ``twist_clamped``, infeasible steps and the shield's
median/p99 time. ``OcclusionIBVS-Arm-v0`` is the scene whose sphere hits the forearm of a
controller that does not yield: on the other four the collision barriers never bind.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from agents.evaluation import EvalConfig, run_evaluation

ARM_SCENES = ("OcclusionIBVS-v0", "OcclusionIBVS-Block-v0", "OcclusionIBVS-Fast-v0", "OcclusionIBVS-Multi-v0",
              "OcclusionIBVS-Arm-v0")
ARM_CONTROLLERS = ("mpc", "ibvs", "ppo")
ARM_SPACES = ("camera", "joint")
PPO_MODEL = "models/ppo_prcbc.zip"
COLUMNS = ("episodes", "success_rate", "occlusion_episodes", "arm_collision_episodes", "min_clearance_m_min",
           "collision_active_steps", "joint_limit_hit_steps", "twist_clamped_steps", "infeasible_steps",
           "filter_time_us_median", "filter_time_us_p99")


def _short(scene: str) -> str:
    return scene.replace("OcclusionIBVS-", "").replace("-v0", "") if scene != "OcclusionIBVS-v0" else "v0"


def arm_configs(episodes: int = 20, workers: int | None = 1, max_steps: int | None = None,
                scenes=ARM_SCENES, controllers=ARM_CONTROLLERS) -> list[EvalConfig]:
    """Every cell's config (scene-major, then controller, then space); PPO only if its model exists
    and fits the scene's observation shapes (:func:`agents.benchmark.cell_unavailable`)."""
    from agents.benchmark import cell_unavailable

    out = []
    for scene in scenes:
        for ctrl in controllers:
            if ctrl == "ppo":
                if not Path(PPO_MODEL).exists():
                    continue
                name = f"ppo:{PPO_MODEL}"
            else:
                name = ctrl
            for space in ARM_SPACES:
                cfg = EvalConfig(episodes=episodes, controller=name, shield="prcbc_robust", env_id=scene,
                                 space=space, workers=workers or 1, max_steps=max_steps,
                                 name=f"{_short(scene)}/{ctrl}_{space}")
                if ctrl == "ppo" and cell_unavailable(cfg) is not None:
                    break
                out.append(cfg)
    return out


def run_arm_suite(out_dir, *, episodes=None, workers=None, max_steps=None, progress=True, command_line="",
                  scenes=ARM_SCENES, controllers=ARM_CONTROLLERS) -> dict:
    """Run every cell of :func:`arm_configs`; write ``arm.json`` and ``arm.md``; return the document."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cells = {}
    t0 = time.time()
    for cfg in arm_configs(episodes or 20, workers, max_steps, scenes, controllers):
        summary = run_evaluation(cfg, out / cfg.name, command_line=command_line, progress=progress, plots=False)
        cells[cfg.name] = {k: summary.get(k) for k in COLUMNS}
        (out / "arm.json").write_text(json.dumps({"command_line": command_line, "cells": cells,
                                                  "wall_time_s": time.time() - t0}, indent=2))
    doc = {"command_line": command_line, "cells": cells, "wall_time_s": time.time() - t0}
    (out / "arm.json").write_text(json.dumps(doc, indent=2))
    (out / "arm.md").write_text(arm_table(cells))
    return doc


def arm_table(cells: dict) -> str:
    """The Markdown table of the cells."""
    head = ("| cell | episodes | held success | occlusion ep. | arm collision ep. | min clearance m | "
            "collision-active steps | joint-limit hits | twist_clamped steps | infeasible steps | "
            "shield us (median / p99) |")
    lines = [head, "|" + "---|" * 11]
    for name, c in cells.items():
        med, p99 = c.get("filter_time_us_median"), c.get("filter_time_us_p99")
        t = f"{med:.0f} / {p99:.0f}" if med is not None and p99 is not None else "-"
        clear = c.get("min_clearance_m_min")
        clear = f"{clear:+.3f}" if clear is not None else "-"
        lines.append(f"| {name} | {c['episodes']} | {c['success_rate']:.2f} | {c['occlusion_episodes']} | "
                     f"{c['arm_collision_episodes']} | {clear} | {c['collision_active_steps']} | "
                     f"{c['joint_limit_hit_steps']} | {c['twist_clamped_steps']} | "
                     f"{c['infeasible_steps']} | {t} |")
    return "\n".join(lines) + "\n"


def parse_scenes(text: str | None) -> tuple[str, ...]:
    """``--scenes``: a comma-separated subset of :data:`ARM_SCENES`, by full id or short name
    (``v0``, ``Block``, ``Fast``, ``Multi``, ``Arm``; case-insensitive), in the suite's order;
    ``None`` or empty: all of them. Raises :class:`~agents.errors.ConfigError` naming an unknown one."""
    from agents.errors import ConfigError

    if not text:
        return ARM_SCENES
    by_name = {_short(s).lower(): s for s in ARM_SCENES} | {s.lower(): s for s in ARM_SCENES}
    wanted = [t.strip() for t in str(text).split(",") if t.strip()]
    bad = [t for t in wanted if t.lower() not in by_name]
    if bad or not wanted:
        what = f"unknown scene(s) {bad}" if bad else "names no scene"
        raise ConfigError(f"--scenes {text!r}: {what}; choose from "
                          f"{[_short(s) for s in ARM_SCENES]} or their ids {list(ARM_SCENES)}")
    chosen = {by_name[t.lower()] for t in wanted}
    return tuple(s for s in ARM_SCENES if s in chosen)


def _run_suite(out_dir, *, episodes=None, workers=None, max_steps=None, progress=True, command_line="",
               scenes=None):
    return run_arm_suite(out_dir, episodes=episodes, workers=workers, max_steps=max_steps, progress=progress,
                         command_line=command_line, scenes=parse_scenes(scenes))


def _validate_suite(episodes=None, workers=None, max_steps=None, scenes=None):
    return arm_configs(episodes or 20, workers, max_steps, scenes=parse_scenes(scenes))


if __name__ != "__main__":
    from agents.suite import Suite, register_suite

    register_suite(Suite("arm", _run_suite, _validate_suite,
                         "MPC/IBVS/PPO behind prcbc_robust in camera vs joint space on v0, Block, Fast, Multi, Arm "
                         "(agents.arm_suite)", options=("scenes",)))
