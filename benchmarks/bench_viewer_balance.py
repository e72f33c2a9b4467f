"""The viewer's balance-tracked agent with and without its lookahead, side by side.

    python benchmarks/bench_viewer_balance.py [--lookahead 0,2] [--seeds 0,1,2] [TIMELINE.json ...]

Each timeline (default: ``apps/viewer/demo.json``, the 24 s tour of the affect zones, and
``benchmarks/timelines/corners.json``, 60 s over the corners of the descriptor space) is played
by the session ``walknet view --headless --balance --script TIMELINE --lookahead N`` builds, for
each N of ``--lookahead`` in turn, for each sampling seed of ``--seeds`` (``walknet view
--seed``: the same seed makes the same walk, so a seed's runs differ by the lookahead alone),
stepped frame by frame without drawing: the generator's batch, the balance tracker and the
session's bookkeeping, as the window runs them. Printed per run: the falls (each one a reset
onto the target), the mean joint distance between the simulated character and the kinematic
target it tracks (cm, the target as shown: the ghost lags the generator by the lookahead), the
feet's sliding of both (cm/s, physics.metrics over the whole run), and physics milliseconds a frame.
The distance is split in two: ``pose``, each frame's joints about its own root (the pose error),
and ``path``, root to root (the walker's path error, which the balance mode lets grow: it follows
its standing feet, BalanceConfig.follow_stance, while the ghost stays where the generator puts it).

Where the stream runs ahead the controller's reference is differentiated across the present
frame and sees landings coming (BalanceConfig.stream_lookahead, physics.reference.
StreamReference); the price is that the figure lags the steering by that many frames.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
TIMELINES = [ROOT / "apps" / "viewer" / "demo.json",
             ROOT / "benchmarks" / "timelines" / "corners.json"]


def timeline_seconds(path: Path) -> float:
    """The timeline's length: its last event plus that event's ramp, plus 6 s to hold it."""
    import json

    events = json.loads(Path(path).read_text())["events"]
    last = max(events, key=lambda e: e["t"])
    return float(last["t"]) + float(last.get("ramp", 0.0)) + 6.0


def play(timeline: Path, lookahead: int, seconds: float, seed: int = 0) -> dict:
    """One headless balance session over ``timeline`` (no drawing); its figures."""
    from apps.cli import build_parser
    from apps.cmd_view import build_session
    from physics import metrics

    argv = ["view", "--headless", "--balance", "--script", str(timeline),
            "--lookahead", str(lookahead), "--seed", str(seed)]
    session = build_session(build_parser().parse_args(argv))
    ghost, sim, physics_ms = [], [], []
    for _ in range(int(round(seconds * session.fps))):
        session.step()
        lead = session.agents[0]
        physics_ms.append(session.watch.ms("physics"))
        if lead.sim is not None:
            world = session._world([lead.target, lead.sim])
            ghost.append(world[0] + [0.0, lead.tracker.height_offset, 0.0])
            sim.append(world[1])
    falls = session.falls + sum(a.tracker.falls for a in session.physical)
    ghost, sim = np.array(ghost), np.array(sim)
    root = session.skeleton.root_index()
    rel = (sim - sim[:, root:root + 1]) - (ghost - ghost[:, root:root + 1])
    slide = [metrics.motion_metrics(p, session.skeleton, session.fps, floor=0.0).foot_slide_cm_s
             for p in (ghost, sim)]
    return {"falls": falls, "frames": len(sim),
            "pose_cm": 100.0 * float(np.linalg.norm(rel, axis=-1).mean()),
            "path_cm": 100.0 * float(np.linalg.norm(sim[:, root] - ghost[:, root], axis=-1).mean()),
            "slide_target": slide[0], "slide_sim": slide[1],
            "physics_ms": float(np.median(physics_ms))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("timelines", type=Path, nargs="*", default=TIMELINES)
    p.add_argument("--lookahead", default="0,2", help="frames, comma-separated (default 0,2)")
    p.add_argument("--seeds", default="0,1,2", help="sampling seeds, comma-separated (0,1,2)")
    p.add_argument("--seconds", type=float, default=None,
                   help="length of each run (default: the timeline's own, plus 6 s)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    values = [int(x) for x in args.lookahead.split(",")]
    print(f"{'timeline':14s} {'seed':>4s} {'lookahead':>9s} {'falls':>5s} {'seconds':>7s} "
          f"{'pose':>7s} {'path':>7s} "
          f"{'slide target':>12s} {'slide sim':>9s} {'physics':>8s}")
    totals = {v: 0 for v in values}
    for path in args.timelines:
        seconds = args.seconds or timeline_seconds(path)
        for seed in [int(x) for x in args.seeds.split(",")]:
            for v in values:
                t0 = time.perf_counter()
                r = play(path, v, seconds, seed)
                totals[v] += r["falls"]
                print(f"{path.stem:14s} {seed:4d} {v:9d} {r['falls']:5d} {r['frames'] / 30.0:7.1f} "
                      f"{r['pose_cm']:5.1f}cm {r['path_cm']:5.0f}cm {r['slide_target']:10.1f}   "
                      f"{r['slide_sim']:9.1f} {r['physics_ms']:6.1f}ms  "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print("falls in all: " + ", ".join(f"lookahead {v}: {n}" for v, n in totals.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
