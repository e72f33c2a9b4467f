"""Frame rate of the viewer, side by side: ``python benchmarks/bench_viewer.py [--seconds S]``.

Renders headless (the window's code path) at 1280x720 for each setting and prints frames per
second of wall time, the ratio to the first setting, and the CPU time the process spent per
frame (all its threads: Python, torch, MuJoCo and llvmpipe's rasteriser). The machine's load
average is printed with them: on a shared 2-core machine other jobs take the rasteriser's cores,
so wall-clock frame rates drop with load while CPU time per frame does not; on an idle 2-core
machine the frame rate is at least 1000 / (CPU ms per frame).
"""
from __future__ import annotations

import argparse
import os

import torch

SETTINGS = [
    ("1 agent, kinematic", ["--crowd", "1", "--no-physics"]),
    ("1 agent, physics (assist)", ["--crowd", "1"]),
    ("crowd of 20, physics where it fits", ["--crowd", "20"]),
]


def main(argv=None) -> int:
    from apps.cli import build_parser
    from apps.cmd_view import build_session
    from apps.viewer.headless import egl_context, run_headless

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="model (default: the shipped one)")
    p.add_argument("--seconds", type=float, default=8.0, help="walk length per setting (8)")
    p.add_argument("--size", default="1280x720")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    w, h = (int(v) for v in args.size.split("x"))
    ctx = egl_context()
    print(f"renderer: {ctx.info['GL_RENDERER']}, {os.cpu_count()} cores, {w}x{h}")
    base = None
    for name, opts in SETTINGS:
        # The viewer's own command line, so the benchmark builds what `walknet view` builds.
        argv = ["view", "--headless", "--follow", *opts]
        if args.checkpoint:
            argv += ["--checkpoint", args.checkpoint]
        session = build_session(build_parser().parse_args(argv))
        load = os.getloadavg()[0]
        t0 = os.times()
        r = run_headless(session, args.seconds, (w, h), progress=False, ctx=ctx)
        t1 = os.times()
        cpu_ms = (t1.user + t1.system - t0.user - t0.system) * 1000.0 / r.frames
        f = r.figures
        base = base or r.fps
        print(f"{name:36s} {r.fps:5.1f} frames/s  x{r.fps / base:4.2f}  cpu {cpu_ms:5.1f} ms/frame  "
              f"generate {f.generate_ms:5.1f} ms  physics {f.physics_ms:5.1f} ms  "
              f"render {f.render_ms:5.1f} ms  ({f.physical}/{f.agents} simulated, "
              f"load {load:.1f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
