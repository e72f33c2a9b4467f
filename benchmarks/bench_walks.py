"""How a checkpoint walks, per descriptor, beside recorded takes measured the same way.

    python benchmarks/bench_walks.py [--checkpoint CKPT] [--data DIR] [--seconds 20] [--seeds 3]

For each descriptor: ``--seeds`` walks of ``--seconds`` from ``Generator(rng=seed)``, the first
3 s dropped, and their mean root speed, cadence, turn rate, the lower foot point's median floor
speed (stance-foot speed: 0.01 m/s in recorded walks) and foot sliding as physics.metrics
defines it, plus the re-seeds (runaway recoveries). With ``--data`` (default ../shared/data/bandai
when it exists), the same columns for a few recorded takes of the matching styles follow. This
is the table in walknet/data/LICENSE-checkpoint.md ("How it walks").
"""
from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from physics.metrics import motion_metrics  # noqa: E402
from walknet.bvh import Motion, read_bvh  # noqa: E402
from walknet.checkpoint import Checkpoint, default_checkpoint_path  # noqa: E402
from walknet.descriptor import Descriptor  # noqa: E402
from walknet.footlock import stance_speed  # noqa: E402
from walknet.gait import gait_features  # noqa: E402
from walknet.generator import Generator  # noqa: E402

DESCRIPTORS = {
    "default (walk, V2 A2, D0)": Descriptor(),
    "direction +0.6": Descriptor(direction=0.6),
    "direction -0.6": Descriptor(direction=-0.6),
    "function run": Descriptor(function="run"),
    "valence 3, arousal 3": Descriptor(valence=3.0, arousal=3.0),
    "valence 1, arousal 1": Descriptor(valence=1.0, arousal=1.0),
    "valence 3, arousal 1 (unseen)": Descriptor(valence=3.0, arousal=1.0),
    "signature elderly": Descriptor(signature="elderly"),
}
RECORDED = ["dataset-2/dataset-2_walk_normal_001", "dataset-2/dataset-2_walk_active_001",
            "dataset-2/dataset-2_walk-turn-right_normal_001", "dataset-2/dataset-2_run_normal_001",
            "dataset-1/dataset-1_walk_happy_001", "dataset-1/dataset-1_walk_sad_001",
            "dataset-2/dataset-2_walk_elderly_001"]
SKIP_S = 3.0


def measure(motion: Motion) -> np.ndarray:
    g = gait_features(motion)
    slide = motion_metrics(motion.world_positions(), motion.skeleton, motion.fps).foot_slide_cm_s
    return np.array([g.speed, g.cadence / 60.0, g.turn_rate, stance_speed(motion), slide])


def row(name: str, values: np.ndarray, reseeds: str) -> str:
    speed, steps, turn, stance, slide = values
    return (f"| {name} | {speed:.2f} m/s | {steps:.1f} | {turn:+.0f} deg/s | {stance:.2f} m/s "
            f"| {slide:.0f} cm/s | {reseeds} |")


def main(argv=None) -> int:
    root = Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--data", type=Path, default=root.parent / "shared" / "data" / "bandai")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--seeds", type=int, default=3)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(1)
    ck = Checkpoint.load(args.checkpoint or default_checkpoint_path())
    frames = int(round(args.seconds * ck.spec.fps))
    skip = int(round(SKIP_S * ck.spec.fps))
    print(f"{args.checkpoint or default_checkpoint_path()}: {args.seeds} walks of "
          f"{args.seconds:g} s per descriptor, first {SKIP_S:g} s dropped\n")
    header = ("| {} | root speed | steps/s | turn rate | stance-foot speed | foot sliding "
              "| re-seeds |\n| --- | --- | --- | --- | --- | --- | --- |")
    print(header.format("descriptor"))
    for name, d in DESCRIPTORS.items():
        vals, reseeds = [], []
        for seed in range(args.seeds):
            gen = Generator(ck, rng=seed)
            vals.append(measure(gen.generate(d, frames).slice(skip)))
            reseeds.append(gen.reseeds)
        print(row(name, np.nanmean(vals, axis=0), "/".join(map(str, reseeds))), flush=True)
    if args.data.is_dir():
        print("\nrecorded takes, measured the same way:\n")
        print(header.format("recorded take"))
        for stem in RECORDED:
            path = args.data / f"{stem}.bvh.gz"
            if path.exists():
                print(row(path.name.removesuffix(".bvh.gz"),
                          measure(read_bvh(path).resample(ck.spec.fps)), "-"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
