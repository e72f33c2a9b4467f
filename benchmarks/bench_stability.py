"""Long-rollout stability of checkpoints side by side: the 80 corners of the descriptor space and
80 random descriptors of the whole request box.

    python benchmarks/bench_stability.py CKPT [CKPT ...] [--minutes 1] [--data DIR] [--random 80]
        [--unbounded-gains] [--extrapolate-coupling] [--watchdog] [--rng 0,1]

For each checkpoint, ``walknet.evaluation.check_stability`` (the check ``walknet eval`` runs, with
its thresholds) over two descriptor sets: the corners (direction +-1, valence and arousal 0 and 4,
each pure signature and function) and ``--random`` descriptors drawn over the request box by
``walknet.freerun.request_box_descriptors`` from a fixed seed that no training uses (12345), so a
checkpoint trained with free-running chains is measured on descriptors its chains did not hold.
A descriptor passes when it is never re-seeded, at most 1% of its 2 s windows are frozen and at
most 1% of its frames leave the data's range by more than 10% of it. The generator runs with
its default settings (gains bounded, the coupling gains held to the labels' affect range), or
with ``--unbounded-gains`` / ``--extrapolate-coupling``; the check always runs without the freeze
watchdog (``GeneratorConfig.freeze_s``). ``--watchdog`` then runs each set again as a user gets
it, the watchdog on, and counts the frozen figures it re-seeds, per descriptor. ``--rng`` runs
each set once per generator seed (the check's own is 0) and names the descriptors that fail.
"""
from __future__ import annotations

import argparse
import itertools
import logging
import os
from dataclasses import replace
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import torch  # noqa: E402

from walknet.checkpoint import Checkpoint  # noqa: E402
from walknet.corpus import Corpus  # noqa: E402
from walknet.descriptor import Descriptor  # noqa: E402
from walknet.evaluation import (DataRanges, StabilityConfig, check_stability,  # noqa: E402
                                descriptor_corners)
from walknet.freerun import request_box_descriptors  # noqa: E402
from walknet.generator import BatchGenerator, GeneratorConfig  # noqa: E402

RANDOM_SEED = 12345


def measure(ck: Checkpoint, ranges: DataRanges, descriptors, minutes: float,
            config: GeneratorConfig, rng: int = 0) -> dict:
    check = check_stability(ck, ranges, StabilityConfig(minutes=minutes), corners=descriptors,
                            generator_config=config, rng=rng)
    rows = check.values["corners"]
    return {"stable": sum(r["passed"] for r in rows), "n": len(rows),
            "reseeds": sum(r["reseeds"] for r in rows),
            "frozen": sum(r["frozen_fraction"] > 0.01 for r in rows),
            "out": sum(r["out_of_range_fraction"] > 0.01 for r in rows),
            "failed": [corner_name(d) for d, r in zip(descriptors, rows) if not r["passed"]]}


def watchdog_reseeds(ck: Checkpoint, descriptors, minutes: float,
                     config: GeneratorConfig) -> tuple[int, int, list[tuple[str, int]]]:
    """The descriptors run ``minutes`` together (seed 0, as the check) with the freeze watchdog
    on: (re-seeds, of them freezes, [(descriptor, re-seeds)] for those re-seeded)."""
    if not config.freeze_s:
        config = replace(config, freeze_s=GeneratorConfig().freeze_s)
    gen = BatchGenerator(ck, len(descriptors), rng=0, config=config)
    for _ in range(int(round(minutes * 60 * gen.fps))):
        gen.step(descriptors)
    hit = [(corner_name(descriptors[i]), int(gen.reseeds_per_agent[i]))
           for i in range(len(descriptors)) if gen.reseeds_per_agent[i]]
    return gen.reseeds, gen.freezes, hit


def corner_name(d: Descriptor) -> str:
    sig = max(d.signature, key=d.signature.get)
    fun = max(d.function, key=d.function.get)
    return f"D{d.direction:+.2g} v{d.valence:.2g} a{d.arousal:.2g} {sig} {fun}"


def main() -> None:
    root = Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", type=Path, nargs="+")
    p.add_argument("--minutes", type=float, default=1.0)
    p.add_argument("--random", type=int, default=80)
    p.add_argument("--data", type=Path, default=root.parent / "shared" / "data" / "bandai")
    p.add_argument("--unbounded-gains", action="store_true",
                   help="GeneratorConfig(bound_gains=False) instead of the default")
    p.add_argument("--extrapolate-coupling", action="store_true",
                   help="GeneratorConfig(hold_coupling=False) instead of the default")
    p.add_argument("--rng", default="0",
                   help="generator seeds, comma-separated: each set runs once per seed (the check "
                        "itself uses 0), so a corner that fails at one seed only shows")
    p.add_argument("--watchdog", action="store_true",
                   help="also count the re-seeds of the freeze watchdog (GeneratorConfig.freeze_s), "
                        "which the check itself runs without")
    args = p.parse_args()
    try:
        seeds = [int(s) for s in args.rng.split(",")]
    except ValueError:
        p.error(f"--rng takes comma-separated integers, got {args.rng!r}")
    torch.set_num_threads(1)
    # Re-seed warnings would flood the output; the table counts them.
    logging.getLogger("walknet.generator").setLevel(logging.ERROR)
    config = GeneratorConfig(bound_gains=not args.unbounded_gains,
                             hold_coupling=not args.extrapolate_coupling)
    cks = [Checkpoint.load(c) for c in args.checkpoints]
    corpus = Corpus.from_folder(args.data, skeleton=cks[0].skeleton.fingerprint())
    n_corners = len(descriptor_corners(cks[0].table))
    print(f"stability over {args.minutes:g} min per descriptor: the {n_corners} "
          f"corners, and {args.random} random descriptors of the request box (seed {RANDOM_SEED}); "
          f"gains {'bounded' if config.bound_gains else 'unbounded'}, coupling "
          f"{'held to the labels' if config.hold_coupling else 'extrapolated'}")
    print(f"{'checkpoint':<44}{'set':<8}{'rng':>4}{'stable':>8}{'reseeds':>9}{'frozen':>8}"
          f"{'out':>6}")
    ranges = {}
    for path, ck in zip(args.checkpoints, cks):
        key = ck.spec.reference.tobytes() if ck.spec.reference is not None else None
        if key not in ranges:
            ranges[key] = DataRanges.from_corpus(corpus, spec=ck.spec)
        sets = {"corners": descriptor_corners(ck.table)}
        if args.random > 0:     # --random 0: the corners only
            z = request_box_descriptors(ck.table, args.random,
                                        torch.Generator().manual_seed(RANDOM_SEED))
            sets["random"] = [Descriptor.from_vector(r, ck.table) for r in z]
        for (name, descriptors), rng in itertools.product(sets.items(), seeds):
            m = measure(ck, ranges[key], descriptors, args.minutes, config, rng)
            print(f"{str(path)[-44:]:<44}{name:<8}{rng:>4}{m['stable']:>5}/{m['n']:<2}"
                  f"{m['reseeds']:>9}{m['frozen']:>8}{m['out']:>6}"
                  + "".join(f"\n    {n}" for n in m["failed"]), flush=True)
            if args.watchdog and rng == seeds[0]:
                total, freezes, hit = watchdog_reseeds(ck, descriptors, args.minutes, config)
                print(f"    with the freeze watchdog: {total} re-seeds ({freezes} frozen figures) "
                      f"at {len(hit)} of {len(descriptors)}"
                      + "".join(f"\n      {n}: {k}" for n, k in hit), flush=True)
    print("stable: descriptors that pass; reseeds: runaway recoveries in all; frozen / out: "
          "descriptors with more than 1% of windows frozen / frames out of range")


if __name__ == "__main__":
    main()
