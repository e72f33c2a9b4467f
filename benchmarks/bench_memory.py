"""Memory growth of a live viewer session: ``python benchmarks/bench_memory.py [--seconds S]``.

A viewer is left running for hours, so whatever it keeps per frame or per solve must be
bounded. This steps the session that ``walknet view --headless`` builds (no drawing: the
renderer's buffers are allocated once) for ``--seconds`` of walk, and prints the Python heap
that tracemalloc sees after a warm-up and at the end, the growth per simulated hour, and the
allocation sites that grew most. tracemalloc sees Python's and numpy's allocations, not
MuJoCo's or torch's own (those are allocated once per model and per generator).
"""
from __future__ import annotations

import argparse
import time
import tracemalloc

import torch
from tqdm import tqdm


def main(argv=None) -> int:
    from apps.cli import build_parser
    from apps.cmd_view import build_session

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=120.0, help="simulated walk (120)")
    p.add_argument("--warmup", type=float, default=10.0, help="seconds before the first count")
    p.add_argument("--mode", choices=("balance", "assist"), default="balance")
    p.add_argument("--top", type=int, default=8, help="allocation sites to list (8)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    opts = ["--balance"] if args.mode == "balance" else []
    session = build_session(build_parser().parse_args(["view", "--headless", *opts]))
    fps = session.fps
    warm, total = int(args.warmup * fps), int((args.warmup + args.seconds) * fps)
    mid = (warm + total) // 2
    tracemalloc.start(1)
    t0 = time.perf_counter()
    heap = {}
    for i in tqdm(range(total), desc=f"stepping ({args.mode})", unit="frame"):
        if i == warm:
            first = tracemalloc.take_snapshot()
        if i in (warm, mid):
            heap[i] = tracemalloc.get_traced_memory()[0]
        session.step()
    last, heap[total] = tracemalloc.take_snapshot(), tracemalloc.get_traced_memory()[0]
    wall = time.perf_counter() - t0
    tracemalloc.stop()
    print(f"mode {args.mode}, {args.seconds:g} s walked after {args.warmup:g} s warm-up "
          f"({wall:.0f} s wall, tracemalloc on)")
    print(f"traced heap: {heap[warm] / 1e6:.2f} MB -> {heap[mid] / 1e6:.2f} MB at half time "
          f"-> {heap[total] / 1e6:.2f} MB")
    for name, a, b in (("whole run", warm, total), ("second half", mid, total)):
        grow, s = heap[b] - heap[a], (b - a) / fps
        print(f"  growth over the {name}: {grow / 1e6:+.3f} MB = "
              f"{grow / s * 3600.0 / 1e6:+.2f} MB per simulated hour")
    print(f"sites that grew most (of the whole {args.seconds:g} s; physics/records.py's "
          "Samples grow to their fixed capacity, 0.5 MB each):")
    for stat in last.compare_to(first, "lineno")[:args.top]:
        frame = stat.traceback[0]
        print(f"  {stat.size_diff / 1e3:+9.1f} kB {stat.count_diff:+7d} blocks  "
              f"{frame.filename.split('/work/main/')[-1]}:{frame.lineno}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
