"""What the kinematic input asks of a body's feet, before any physics: recorded takes against
generated walks.

    python benchmarks/bench_reference.py TAKE.bvh.gz ... [--seconds 20] [--no-generated]

For each recorded take given and each generated walk of ``bench_balance.py --generated`` (the
shipped checkpoint, ``--seconds`` each), the balance mode's repaired whole-take reference is built
(stance anchoring, planting, centre-of-mass re-planning: ``physics.reference.MotionReference``)
and measured, with no simulation:

- ``slide``: the kinematic input's foot sliding as given (cm/s, physics/metrics.py);
- ``path``: how fast the stance anchoring moved the input's path so its standing foot stays put
  (cm/s);
- ``edge``: the share of the repaired reference's planted frames in which the sole corners that
  touch the floor span no polygon, a sole standing on an edge or a corner, where a loaded foot
  has no centre of pressure to hold;
- ``CoP out``: how far (cm, mean and 95th percentile) the linear inverted pendulum's centre of
  pressure, which the reference's centre of mass needs, lies outside the touching soles in the
  other planted frames (``MotionReference.support_check``).

A body that tracks the reference has to make up both in its own motion; the balance tables
(``bench_balance.py``) print the same two columns beside the falls.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_balance import generated_cases, mode_config  # noqa: E402

from physics import metrics  # noqa: E402
from physics.frames import vec_from_mj  # noqa: E402
from physics.mjcf import build_humanoid, find_model  # noqa: E402
from physics.tracking import Tracker  # noqa: E402
from walknet.bvh import Motion, read_bvh  # noqa: E402


def measure(model, motion: Motion) -> dict:
    """The input's sliding, the anchoring's path repair and the repaired reference's support
    check, for one whole motion."""
    tracker = Tracker(model, motion, mode_config("balance", offline=True))
    check = tracker.controller.support_check()
    kin = metrics.motion_metrics(motion.world_positions(), motion.skeleton, motion.fps)
    return {"slide": kin.foot_slide_cm_s,
            "path": metrics.path_repair(vec_from_mj(tracker.anchor_offsets),
                                        motion.fps)["speed_cm_s"],
            "edge": check.unsupported, "cop_out": check.cop_out_cm,
            "cop_p95": check.cop_out_p95_cm}


def print_row(name: str, r: dict) -> None:
    print(f"{name[:44]:44s} {r['slide']:6.1f} {r['path']:6.1f} {100 * r['edge']:5.0f}% "
          f"{r['cop_out']:7.2f} {r['cop_p95']:7.2f}", flush=True)


def summary(what: str, rows: list[dict]) -> str:
    med = {k: np.nanmedian([r[k] for r in rows]) for k in ("slide", "path", "edge", "cop_out")}
    return (f"{what}: {len(rows)}; medians: sliding {med['slide']:.1f} cm/s, path repair "
            f"{med['path']:.1f} cm/s, on a sole edge {100 * med['edge']:.0f}% of planted frames "
            f"(max {100 * np.nanmax([r['edge'] for r in rows]):.0f}%), centre of pressure outside "
            f"the soles {med['cop_out']:.2f} cm")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("takes", type=Path, nargs="*", help="recorded takes (.bvh or .bvh.gz)")
    ap.add_argument("--seconds", type=float, default=20.0,
                    help="length of each generated walk (default 20)")
    ap.add_argument("--no-generated", action="store_true", help="the recorded takes only")
    args = ap.parse_args(argv)
    print(f"{'input':44s} {'slide':>6s} {'path':>6s} {'edge':>6s} {'CoP out':>7s} {'p95':>7s}")
    recorded, generated = [], []
    for path in args.takes:
        motion = read_bvh(path).resample(30.0)
        model = find_model(motion.skeleton) or build_humanoid(motion.skeleton, None, motion)
        recorded.append(measure(str(model) if isinstance(model, Path) else model, motion))
        print_row(path.name, recorded[-1])
    if not args.no_generated:
        from walknet.checkpoint import Checkpoint, default_checkpoint_path
        from walknet.generator import Generator

        gen = Generator(Checkpoint.load(default_checkpoint_path()))
        model = find_model(gen.skeleton) or build_humanoid(gen.skeleton, None, None)
        model = str(model) if isinstance(model, Path) else model
        for name, descs in generated_cases(args.seconds):
            gen.reset()
            motion = Motion.from_poses([gen.step(d) for d in descs], gen.fps, name)
            generated.append(measure(model, motion))
            print_row(f"generated {name}", generated[-1])
    print()
    if recorded:
        print(summary("recorded takes", recorded))
    if generated:
        print(summary("generated walks", generated))
    return 0


if __name__ == "__main__":
    sys.exit(main())
