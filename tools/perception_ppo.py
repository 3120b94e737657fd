"""The shipped PPO policy (trained on projections) on image features, beside the same runs on projections.

    python tools/perception_ppo.py [--episodes 10] [--image-scale 0.5] [--model models/ppo_prcbc.zip]
        [--out benchmarks/results/perception/ppo.json]

``ppo:MODEL`` behind ``prcbc_robust`` (``sigma = 0.9``) on ``OcclusionIBVS-v0``:
(a) ``image``: image features with the calibrated ``noise_std`` and invalid margin of
``summary_scale0.5.json``; (b) ``projection``: projection features (the env's default
Gaussian noise, ``sqrt(10)`` px) with the shield's default ``noise_std``, the shipped
policy's training setting; (c) ``projection_absent``: (b) with
``obstacle_out_of_view="absent"`` (the out-of-view sphere reported as image mode reports
it), which separates that one difference from the detector's. Seeds ``0 .. episodes-1``,
one worker.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.perception_closed_loop import KEYS, _run, shield_params  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--image-scale", type=float, default=0.5)
    ap.add_argument("--model", default=str(ROOT / "models" / "ppo_prcbc.zip"))
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/perception/ppo.json"))
    args = ap.parse_args(argv)
    cal = json.loads((ROOT / "benchmarks/results/perception/summary_scale0.5.json").read_text())["calibration"]
    sp = shield_params(cal)
    ctl = "ppo:" + str(args.model)
    rows = {"image": _run("ppo image", "OcclusionIBVS-v0", ctl, sp, args.episodes, args.image_scale),
            "projection": _run("ppo projection", "OcclusionIBVS-v0", ctl, {"confidence": 0.9}, args.episodes,
                               None),
            "projection_absent": _run("ppo projection, out-of-view sphere absent", "OcclusionIBVS-v0", ctl,
                                      {"confidence": 0.9}, args.episodes, None,
                                      {"obstacle_out_of_view": "absent"})}
    out = {"command": "python tools/perception_ppo.py " + " ".join(argv or sys.argv[1:]), "keys": list(KEYS),
           **rows}
    Path(args.out).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
