"""Pose <-> qpos conversion speed (physics/frames.py), per frame as a live stream converts it.

    python benchmarks/bench_frames.py [--take FILE.bvh.gz] [--against OTHER_CHECKOUT] [--repeats 7]

A live stream's tracker converts every frame on its own (``pose_to_qpos`` for the reference,
``qpos_to_pose`` for the simulated pose), where the numpy calls' overhead, not their arithmetic,
is the cost. Printed: microseconds per call of ``pose_to_qpos`` and ``qpos_to_pose`` on single
frames, and of ``motion_to_qpos`` on the whole take (best of ``--repeats`` rounds of 200 calls).
With ``--against`` the same calls of another checkout's ``physics/frames.py`` (an earlier
revision: ``git worktree add /tmp/old REV``) run in this process, alternated round by round with
this one's, their ratio printed beside them, and every result compared bit for bit.
Without ``--take`` a procedural walk on the synthetic skeleton is used (no ../shared needed).
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def load_frames(checkout: Path, name: str):
    """``physics/frames.py`` of ``checkout`` as a module of its own."""
    spec = importlib.util.spec_from_file_location(name, Path(checkout) / "physics" / "frames.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def fresh_layout(motion):
    """A humanoid layout of its own (each frames module caches its tables on the layout)."""
    from physics.mjcf import build_humanoid, find_model, load_humanoid

    found = find_model(motion.skeleton)
    return load_humanoid(found if found is not None else build_humanoid(motion.skeleton, None,
                                                                        motion)).layout


def calls(frames, layout, motion):
    """name -> (zero-argument call, its result) for one frames module."""
    pose = motion.frame(motion.num_frames // 2)
    q = frames.pose_to_qpos(layout, pose)
    out = {
        "pose_to_qpos (1 frame)": lambda: frames.pose_to_qpos(layout, pose),
        "qpos_to_pose (1 frame)": lambda: frames.qpos_to_pose(layout, q, pose),
        f"motion_to_qpos ({motion.num_frames} frames)":
            lambda: frames.motion_to_qpos(layout, motion.rotations, motion.translations),
    }
    return out


def as_array(result) -> np.ndarray:
    if hasattr(result, "rotations"):
        return np.concatenate([result.rotations.ravel(), result.translations.ravel()])
    return np.asarray(result)


def best_us(fn, n: int = 200) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def main(argv=None) -> int:
    from walknet.bvh import read_bvh
    from walknet.synthetic import make_walk

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--take", type=Path, default=None)
    p.add_argument("--against", type=Path, default=None, help="another checkout to compare with")
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)
    motion = (read_bvh(args.take).resample(30.0) if args.take else make_walk(seconds=6.0))
    trees = {"this": load_frames(ROOT, "frames_this")}
    if args.against:
        trees["against"] = load_frames(args.against, "frames_against")
    suites = {k: calls(m, fresh_layout(motion), motion) for k, m in trees.items()}
    best = {k: {name: np.inf for name in suite} for k, suite in suites.items()}
    for _ in range(args.repeats):
        for k, suite in suites.items():
            for name, fn in suite.items():
                best[k][name] = min(best[k][name], best_us(fn))
    print(f"take: {args.take.name if args.take else 'synthetic walk'}; best of {args.repeats} "
          "rounds of 200 calls, microseconds per call")
    for name in suites["this"]:
        line = f"  {name:34s} this {best['this'][name]:8.1f}"
        if "against" in suites:
            same = np.array_equal(as_array(suites["this"][name]()),
                                  as_array(suites["against"][name]()))
            line += (f"   against {best['against'][name]:8.1f}   ratio "
                     f"{best['against'][name] / best['this'][name]:4.2f}x faster   "
                     f"{'bit-identical' if same else 'RESULTS DIFFER'}")
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
