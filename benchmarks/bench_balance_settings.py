"""Balance-mode settings compared on recorded takes, each tracked from several start frames.

    python benchmarks/bench_balance_settings.py TAKE.bvh.gz ... [--starts 0,7,15] [--push 150]
        [--set com_horizontal=1,step_limit=0.3] [--set ...] [--skip-defaults] [--list-falls]

Each ``--set`` is one configuration: ``BalanceConfig`` or ``RepairConfig`` fields overridden
(comma-separated ``name=value``; a switch such as ``plant_feet`` takes 0 or 1), or the
tracker's ``anchor_stance`` switch (``anchor_stance=0``: no stance anchoring); the defaults
run first unless ``--skip-defaults``. Every take is tracked whole in the balance
mode (no QP time limit, as in ``bench_balance.py --table``) from each start frame of
``--starts``: the walker's outcome is chaotic, so a single run per take moves by a few walks
from noise (a start a few frames later, or a rounding-level change, turns one fall into none or
two), and only differences that hold across the starts mean anything. Printed per
configuration: runs without a fall out of all, total falls (how many were path drift), the
median MPJPE of each start, and the balance margin: the median over the runs of each run's
median capture-point error (``BalanceStats.capture_error_cm``), and for each ``--set`` run after
the defaults, a paired comparison with them run by run (in how many runs lower, the median
change, the Wilcoxon signed-rank p-value): continuous where falls are counts, so it separates
settings that the fall totals leave within their noise. ``--list-falls`` names every run that
fell: the take, its start frame, and each fall's time and reason.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_balance import (mode_config, parse_setting, push_directions, pushed,  # noqa: E402
                           settable)

from physics import metrics  # noqa: E402
from physics.balance import limit_blas_threads  # noqa: E402
from physics.mjcf import build_humanoid, find_model, load_humanoid  # noqa: E402
from physics.repair import RepairConfig  # noqa: E402
from physics.tracking import Tracker  # noqa: E402
from walknet.bvh import read_bvh  # noqa: E402


def tracker_config(setting: dict):
    """The offline balance-mode TrackerConfig of one ``parse_setting`` result."""
    repair = {k: v for k, v in setting.items() if k in settable(RepairConfig)}
    balance = {k: v for k, v in setting.items() if k not in repair and k != "anchor_stance"}
    cfg = mode_config("balance", balance, offline=True)
    cfg.anchor_stance = setting.get("anchor_stance")
    if repair:
        cfg.repair = replace(cfg.repair or RepairConfig(), **repair)
    return cfg


def run_setting(motions, models, starts, setting: dict, progress: bool = True,
                push: float = 0.0, names: list[str] | None = None) -> dict:
    """Every take from every start, and with ``push`` > 0 the same pushed from the side and from
    behind (``push`` N for 0.2 s at 1 s, as ``bench_balance.py --table`` pushes). ``names``: the
    takes' names, for the ``fallen`` list (take, start, the falls' times and reasons)."""
    runs = falls = drift = clean = 0
    pushes = pushes_ok = push_falls = 0
    mpjpe = {s: [] for s in starts}
    margin = []     # per run, in job order: the median capture-point error, cm
    fallen = []
    names = names or [f"take {i}" for i in range(len(motions))]
    jobs = [(n, m, h, s) for n, m, h in zip(names, motions, models) for s in starts]
    for name, motion, humanoid, start in tqdm(jobs, desc=str(setting or "defaults"), leave=False,
                                        disable=not progress):
        clip = motion.slice(start, motion.num_frames) if start else motion
        tracker = Tracker(humanoid, clip, tracker_config(setting))
        result = tracker.run()
        runs += 1
        falls += result.falls
        drift += result.fall_reasons.count("path drift")
        clean += result.falls == 0
        if result.falls:
            fallen.append({"take": name, "start": start, "seconds": clip.num_frames / clip.fps,
                           "times": list(result.fall_times), "reasons": list(result.fall_reasons)})
        mpjpe[start].append(metrics.mpjpe_cm(result.physics.world_positions(),
                                             result.placed.world_positions()))
        margin.append(tracker.controller.stats.capture_error_cm()["median"])
        if push > 0:
            for direction in push_directions(clip).values():
                t = pushed(humanoid, clip, "balance", push * direction,
                           config=tracker_config(setting))
                pushes += 1
                pushes_ok += t.falls == 0
                push_falls += t.falls
    return {"runs": runs, "clean": clean, "falls": falls, "drift": drift,
            "mpjpe_median": {s: float(np.median(v)) for s, v in mpjpe.items()},
            "capture_error_cm": margin, "fallen": fallen,
            "pushes": pushes, "pushes_survived": pushes_ok, "push_falls": push_falls}


def paired_margin(runs: list[float], base: list[float]) -> str:
    """A setting's per-run capture-point errors against the defaults' on the same runs: in how
    many runs lower, the median change (cm) and the Wilcoxon signed-rank p-value."""
    from scipy.stats import wilcoxon

    d = np.asarray(runs) - np.asarray(base)
    if not np.any(d):
        return "capture point as the defaults' in every run"
    return (f"capture point nearer the reference's than the defaults' in {int((d < 0).sum())} of "
            f"{len(d)} runs (median change {np.median(d):+.1f} cm, Wilcoxon p "
            f"{wilcoxon(d).pvalue:.3f})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("takes", type=Path, nargs="+", help="recorded takes (.bvh or .bvh.gz)")
    ap.add_argument("--starts", default="0,7,15",
                    help="start frames (at 30 fps) each take is tracked from, comma-separated")
    ap.add_argument("--set", dest="settings", action="append", default=[],
                    help="BalanceConfig / RepairConfig overrides, NAME=VALUE[,NAME=VALUE...]; "
                         "repeatable")
    ap.add_argument("--push", type=float, default=0.0,
                    help="also push every run from the side and from behind with this many N "
                         "for 0.2 s at 1 s (0: no pushes)")
    ap.add_argument("--skip-defaults", action="store_true",
                    help="run only the --set configurations (to split a comparison over processes)")
    ap.add_argument("--list-falls", action="store_true",
                    help="name every run that fell: take, start frame, the falls' times and "
                         "reasons")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    try:
        starts = [int(s) for s in args.starts.split(",")]
        settings = ([] if args.skip_defaults else [{}]) + [parse_setting(s) for s in args.settings]
    except ValueError as err:
        ap.error(str(err))
    if any(s < 0 for s in starts):
        ap.error("start frames must be >= 0")
    if not settings:
        ap.error("--skip-defaults leaves nothing to run: give --set")
    limit_blas_threads(1)
    motions, models = [], []
    for path in args.takes:
        motion = read_bvh(path).resample(30.0)
        if motion.num_frames <= max(starts) + 30:
            ap.error(f"{path.name}: {motion.num_frames} frames, too short for start "
                     f"{max(starts)}")
        found = find_model(motion.skeleton)
        motions.append(motion)
        models.append(load_humanoid(found) if found is not None
                      else load_humanoid(build_humanoid(motion.skeleton, None, motion)))
    print(f"{len(motions)} take(s), start frames {starts}: {len(motions) * len(starts)} runs "
          "per setting, balance mode")
    base = None
    for setting in settings:
        r = run_setting(motions, models, starts, setting, not args.no_progress, args.push,
                        names=[path.name.split(".")[0] for path in args.takes])
        medians = ", ".join(f"{v:.1f}" for v in r["mpjpe_median"].values())
        pushes = (f"; pushes {args.push:g} N survived {r['pushes_survived']}/{r['pushes']} "
                  f"({r['push_falls']} falls)" if r["pushes"] else "")
        cp = r["capture_error_cm"]
        margin = f"; capture point off the reference's by a median {np.median(cp):.1f} cm"
        if setting and base is not None:
            margin += "; " + paired_margin(cp, base)
        if not setting:
            base = cp
        print(f"{str(setting or 'defaults'):48s} {r['clean']:3d}/{r['runs']} runs without a "
              f"fall, {r['falls']} falls ({r['drift']} path drift), MPJPE medians {medians} cm"
              + pushes + margin, flush=True)
        if args.list_falls:
            for f in r["fallen"]:
                falls = ", ".join(f"{t:.1f} s ({why})" for t, why in zip(f["times"], f["reasons"]))
                print(f"    fell: {f['take']} from frame {f['start']} ({f['seconds']:.1f} s): "
                      + falls, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
