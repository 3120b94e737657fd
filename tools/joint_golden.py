"""Do two versions of the joint-space shield give the same answers? (joint-speed, issue 13)

    python tools/joint_golden.py dump OUT.pkl [--ulp]
    python tools/joint_golden.py compare A.pkl B.pkl

``dump`` runs ``SafetyFilter(space="joint").project_joint`` on a fixed problem set with the
checkout it is run from (``PYTHONPATH=$PWD``) and pickles every answer. The set has the bench's
200 problems (``benchmarks/bench_shield.py``'s ``_joint_problems``, seed 0) for every mode;
60 test-fixture arms with single, 4x2 and 9x3 obstacle states carrying drift, under cone+drift,
disc+drift and no-FoV/no-singularity settings; and 10 steps with no image state, only FoV
features. ``--ulp`` moves every ``v_ref`` by one ulp (``np.nextafter``). That measures how
sensitive one version's answers are to rounding.

``compare`` prints, per status of A's answers, how many answers differ in each flag and the
largest ``qd`` / twist difference. Run it with main's checkout against a branch, and with main
against main ``--ulp``.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import sys
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("joint_rates", "twist", "feasible", "intervened", "status", "active", "max_violation", "iterations")


def _problems():
    sys.path[:0] = [str(ROOT / "benchmarks"), str(ROOT / "tests")]
    import bench_shield as B
    from _arm_fixtures import make_arm, random_q, spheres_near_arm
    from safety.testing import random_multi_state, random_state

    bench = [p[:3] for p in B._joint_problems(argparse.Namespace(seed=0, joint_states=200))]
    rng = np.random.default_rng(123)
    extra = []
    for j in range(60):
        q = random_q(rng)
        arm = make_arm(q, *spheres_near_arm(rng, q, 2, clearance=(0.0, 0.1) if j % 3 else (0.02, 0.1)))
        st = random_multi_state(rng, 9, 3) if j % 4 == 0 else random_multi_state(rng, 4, 2) if j % 4 == 1 \
            else random_state(rng)
        M = st.num_obstacles
        multi = np.ndim(st.obstacle_center) == 2
        st = dataclasses.replace(st, obstacle_image_velocity=rng.normal(0, 0.05, (M, 2) if multi else 2),
                                 obstacle_radius_rate=rng.normal(0, 0.02, M) if multi else float(rng.normal(0, 0.02)))
        d = rng.normal(size=6)
        extra.append((st, arm, rng.uniform(0.3, 6.0) * B.VMAX * d / np.linalg.norm(d)))
    no_state = []
    for _ in range(10):
        q = random_q(rng)
        arm = make_arm(q, *spheres_near_arm(rng, q, 1, clearance=(0.0, 0.05)))
        st = random_state(rng)
        no_state.append((None, arm, 3 * B.VMAX * rng.normal(size=6), (st.features, st.depths, (-0.5, 0.5, -0.4, 0.4))))
    return B.VMAX, {"bench": bench, "extra": extra, "no_state": no_state}


def dump(out: Path, ulp: bool) -> None:
    from safety import InputError, SafetyFilter
    from safety.testing import DEFAULT_NOISE_STD

    vmax, sets = _problems()
    # sigma_floor 0.05 explicit where it was the default when the goldens were first dumped
    s = 0.05
    settings = ((dict(fov=True, sigma_floor=s), "bench"),
                (dict(fov=True, radius_model="cone", obstacle_drift=True, sigma_floor=s), "extra"),
                (dict(fov=False, sigma_floor=None), "extra"),
                (dict(fov=True, obstacle_drift=True, sigma_floor=s), "extra"),
                (dict(fov=True, sigma_floor=s), "no_state"))
    res = {}
    for mode in ("none", "cbc", "prcbc", "prcbc_tight", "prcbc_robust"):
        for kw, which in settings:
            filt = SafetyFilter(mode=mode, confidence=0.9, gamma=2.0, noise_std=DEFAULT_NOISE_STD, v_max=vmax,
                                space="joint", **kw)
            rows = []
            for p in sets[which]:
                v = np.nextafter(p[2], np.inf) if ulp else p[2]
                try:
                    r = filt.project_joint(p[0], p[1], v, fov_features=p[3] if len(p) > 3 else None)
                    rows.append(tuple(getattr(r, f) for f in FIELDS))
                except InputError as e:
                    rows.append(("InputError", str(e)))
            res[(mode, tuple(sorted(kw.items())), which)] = rows
    out.write_bytes(pickle.dumps(res))
    print(f"wrote {out}: {sum(len(v) for v in res.values())} answers")


def compare(a_path: Path, b_path: Path) -> None:
    a, b = pickle.loads(a_path.read_bytes()), pickle.loads(b_path.read_bytes())
    count, worst, viol = Counter(), Counter(), Counter()
    for key in a:
        for ra, rb in zip(a[key], b[key], strict=True):
            if isinstance(ra[0], str):
                count[("error", "n")] += 1
                count[("error", "message")] += ra != rb
                continue
            s = ra[4]
            count[(s, "n")] += 1
            for name in ("feasible", "intervened", "status", "active", "iterations"):
                j = FIELDS.index(name)
                count[(s, name)] += ra[j] != rb[j]
            worst[s] = max(worst[s], float(np.abs(ra[0] - rb[0]).max()), float(np.abs(ra[1] - rb[1]).max()))
            viol[s] = max(viol[s], abs(ra[6] - rb[6]) / max(1e-12, abs(ra[6])))
    for s in sorted({k[0] for k in count}):
        flags = {n: count[(s, n)] for n in ("feasible", "intervened", "status", "active", "iterations", "message")
                 if (s, n) in count}
        print(f"{s:16s} n={count[(s, 'n')]:5d}  max |d qd|,|d twist| = {worst[s]:.3g}  "
              f"max rel d max_violation = {viol[s]:.3g}  differing: {flags}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("out", type=Path)
    d.add_argument("--ulp", action="store_true", help="move every v_ref by one ulp")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "dump":
        dump(args.out, args.ulp)
    else:
        compare(args.a, args.b)


if __name__ == "__main__":
    main()
