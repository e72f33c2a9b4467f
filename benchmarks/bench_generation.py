"""Generation speed and the Gibbs-iterations trade-off, measured side by side in one run.

    python benchmarks/bench_generation.py [--checkpoint CKPT] [--data DIR] [--threads 1]
                                          [--quick] [--out benchmarks/results/generation.txt]

1. One agent: ``Generator.step`` time per frame, against the paper's 6.3 ms and this project's aim
   of 0.5 ms; how much of it is Pose decoding (``PoseDecoder.step`` timed alone).
2. Many agents: ``BatchGenerator.step`` time per frame for growing numbers of agents, and how
   many it advances at 30 fps (aim: 1,000), with and without the Pose decoding.
3. Arithmetic rate: FLOPs of one generation step counted from the model's sizes (the products
   the generator computes: past projections, dynamic biases, (n_gibbs + 1) hidden and visible
   passes), over the measured time, against this machine's torch.matmul rate for a product of
   the same shape, measured in the same run.
4. Gibbs iterations per frame (the main cost; Taylor's code uses 100) against quality: one-step
   prediction error (normalised units, mean over features) on training windows and on recorded
   takes the model never saw (those the labelling table excludes: Bandai's side-steps and
   character styles, given a neutral descriptor), and the stability of long rollouts at the
   corners of affect x function (walknet.evaluation.check_stability).

Timings are medians over repeats; other processes on the machine move them, the ratios printed
beside them come from the same run.
"""
from __future__ import annotations

import argparse
import io
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
PAPER_MS = 6.3
AIM_MS = 0.5
AIM_AGENTS = 1000
GIBBS = (0, 1, 2, 5, 10, 30, 100)


def median_time(fn, repeats: int, inner: int) -> float:
    """Median over ``repeats`` of the mean time of ``inner`` calls (seconds)."""
    fn()  # warm caches and lazy initialisation
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t) / inner)
    return statistics.median(times)


# --- FLOP counts ---------------------------------------------------------------------------------


def factored_flops(cfg, n_gibbs: int) -> int:
    """Multiply-adds x 2 of one agent's step in the factored form (BatchGenerator, n > 1)."""
    D, H, F, U = cfg.n_visible, cfg.n_hidden, cfg.n_factors, cfg.n_past * cfg.n_visible
    past = 2 * U * 2 * F                      # u @ [Au Bu]
    biases = 2 * F * D + 2 * F * H + 2 * F    # gated factors back to a_hat, b_hat
    one_pass = (2 * D * F + F + 2 * F * H) + (2 * H * F + F + 2 * F * D)  # hidden then visible
    return past + biases + (n_gibbs + 1) * one_pass


def collapsed_flops(cfg, n_gibbs: int) -> int:
    """The same for one agent in the collapsed form (z folded into plain matrices)."""
    D, H, U = cfg.n_visible, cfg.n_hidden, cfg.n_past * cfg.n_visible
    return 2 * U * (D + H) + (n_gibbs + 1) * (2 * D * H + 2 * H * D)


def matmul_rate(n: int, k: int, m: int, repeats: int) -> float:
    """FLOP/s of torch.matmul (n, k) @ (k, m) in float32 on this machine, now."""
    a, b = torch.randn(n, k), torch.randn(k, m)
    t = median_time(lambda: torch.matmul(a, b), repeats, max(1, int(2e8 // (2 * n * k * m)) + 1))
    return 2 * n * k * m / t


# --- sections ------------------------------------------------------------------------------------


def single_agent(ck, repeats: int, frames: int):
    from walknet.descriptor import Descriptor
    from walknet.features import PoseDecoder, RootState
    from walknet.generator import Generator

    gen = Generator(ck)
    d = Descriptor()
    t_step = median_time(lambda: gen.step(d), repeats, frames)
    raw = ck.spec.decode(ck.neutral_window[-1:].astype(float))[0]
    raw[[0, 1, 3]] = 0.0  # stand still so that repeated decoding stays near the origin
    dec = PoseDecoder(ck.spec, RootState(0.0, 0.0, 0.0))
    t_decode = median_time(lambda: dec.step(raw), repeats, frames)
    return t_step, t_decode


def fcrbm_step(ck, n: int, n_gibbs: int):
    """A closure doing the FCRBM arithmetic of one generation step for ``n`` agents, as the
    generator does it in the factored form (conditioning on the past window, n_gibbs sampled
    hidden/visible passes, one mean-field pass), through FCRBM's public methods; hidden samples
    from torch.rand. What it leaves out of BatchGenerator.step is bookkeeping and Pose decoding."""
    from walknet.descriptor import Descriptor

    model = ck.model().eval().requires_grad_(False)
    z = torch.from_numpy(np.stack([Descriptor(valence=float(i % 3 + 1)).to_vector(ck.table)
                                   for i in range(n)]).astype(np.float32))
    window = torch.from_numpy(np.broadcast_to(ck.neutral_window, (n,) + ck.neutral_window.shape)
                              .reshape(n, -1).copy())
    gains = model.gains(z)

    @torch.inference_mode()
    def step():
        c = model.condition(window, gains)
        v = window[:, -ck.fcrbm.n_visible:]
        for _ in range(n_gibbs):
            ph = torch.sigmoid(model.hidden_input(v, c))
            v = model.visible_mean((torch.rand(ph.shape) < ph).to(v.dtype), c)
        return model.visible_mean(torch.sigmoid(model.hidden_input(v, c)), c)

    return step


def batched(ck, counts, repeats: int):
    """(agents, full step s, FCRBM arithmetic s) per count, and one PoseDecoder.step (s)."""
    from walknet.descriptor import Descriptor
    from walknet.features import PoseDecoder, RootState
    from walknet.generator import BatchGenerator, GeneratorConfig

    G = GeneratorConfig().n_gibbs
    raw = ck.spec.decode(ck.neutral_window[-1:].astype(float))[0]
    raw[[0, 1, 3]] = 0.0
    dec = PoseDecoder(ck.spec, RootState(0.0, 0.0, 0.0))
    per_decode = median_time(lambda: dec.step(raw), repeats, 200)
    rows = []
    for n in counts:
        gen = BatchGenerator(ck, n, rng=0)
        ds = [Descriptor(valence=float(i % 3 + 1), arousal=float(i // 3 % 3 + 1)) for i in range(n)]
        inner = max(1, int(round(0.5 / max(1e-3, n * 3e-4))))
        t = median_time(lambda: gen.step(ds), repeats, inner)
        tm = median_time(fcrbm_step(ck, n, G), repeats, max(1, int(round(0.3 / (n * 2e-5)))))
        rows.append((n, t, tm))
    return rows, per_decode


def agents_at(rate_rows, budget: float, column: int) -> float:
    """Agents advanced within ``budget`` seconds per frame, interpolating the measured (n, t)
    linearly (per-frame time grows about linearly with n) and extrapolating past the last."""
    pts = [(r[0], r[column]) for r in rate_rows]
    for (n0, t0), (n1, t1) in zip(pts, pts[1:]):
        if t0 <= budget <= t1:
            return n0 + (n1 - n0) * (budget - t0) / (t1 - t0)
    n, t = pts[-1]
    if t < budget:
        return n * budget / t  # beyond the largest measured: per-agent cost of the largest
    n, t = pts[0]
    return n * budget / t


def quality_windows(ck, corpus, n: int, rng: np.random.Generator):
    """Training windows: past (n, N, D), next (n, D), descriptors."""
    from walknet.descriptor import Descriptor

    x, z, current = corpus.window_index(ck.fcrbm.n_past)
    pick = rng.choice(len(current), size=min(n, len(current)), replace=False)
    ends = current[pick]
    past = x[ends[:, None] + np.arange(-ck.fcrbm.n_past, 0)[None]]
    descs = [Descriptor.from_vector(z[e].astype(float), ck.table) for e in ends]
    return past, x[ends], descs


def unseen_windows(ck, corpus, folder: Path, n: int, rng: np.random.Generator):
    """Windows of the takes the labelling table excludes, with a neutral descriptor (direction
    from their path): past (n, N, D), next (n, D), descriptors, and how many takes."""
    from walknet.bvh import read_bvh
    from walknet.descriptor import Descriptor
    from walknet.features import motion_to_raw, root_trajectory
    from walknet.labels import direction_labels

    N = ck.fcrbm.n_past
    pasts, nexts, descs, takes = [], [], [], 0
    for name, _ in corpus.skipped:
        paths = list(folder.rglob(f"{name}.bvh*"))
        if not paths:
            continue
        motion = read_bvh(paths[0]).resample(ck.spec.fps)
        if motion.num_frames <= N:
            continue
        raw, _, columns = motion_to_raw(motion, ck.spec.fps)
        if list(columns) != list(ck.spec.columns):
            continue
        x = ck.spec.encode(raw).astype(np.float32)
        xz, yaw = root_trajectory(motion)
        direction = direction_labels(xz, yaw, ck.spec.fps)
        function = "run" if any(k in name for k in ("_run_", "_dash_")) else "walk"
        takes += 1
        for e in range(N, len(x)):
            pasts.append(x[e - N:e])
            nexts.append(x[e])
            descs.append(Descriptor(direction=float(direction[e]), function={function: 1.0}))
    if not pasts:
        return None
    pick = rng.choice(len(pasts), size=min(n, len(pasts)), replace=False)
    return (np.stack([pasts[i] for i in pick]), np.stack([nexts[i] for i in pick]),
            [descs[i] for i in pick], takes)


def one_step_error(ck, windows, n_gibbs: int) -> tuple[float, int]:
    """Mean squared error (normalised units) of the generator's next frame for each window, and
    how many windows ran away (the generator replaced its frame by the neutral one; those count
    with that frame's error)."""
    from walknet.generator import BatchGenerator, GeneratorConfig

    past, nxt, descs = windows[:3]
    gen = BatchGenerator(ck, len(past), rng=0, seed_window=past,
                         config=GeneratorConfig(n_gibbs=n_gibbs))
    gen.step(descs)
    pred = gen.window[:, -1]
    return float(np.mean((pred - nxt) ** 2)), int(gen.reseeds)


def rollout(ck, ranges, n_gibbs: int, minutes: float):
    from walknet.descriptor import Descriptor
    from walknet.evaluation import StabilityConfig, check_stability
    from walknet.generator import GeneratorConfig

    corners = [Descriptor(valence=v, arousal=a, function={f: 1.0})
               for v in (0.0, 4.0) for a in (0.0, 4.0) for f in ck.table.functions]
    c = check_stability(ck, ranges, StabilityConfig(minutes=minutes), corners,
                        GeneratorConfig(n_gibbs=n_gibbs))
    rows = c.values["corners"]
    return {"stable": sum(r["passed"] for r in rows), "corners": len(rows),
            "reseeds": sum(r["reseeds"] for r in rows),
            "frozen": max(r["frozen_fraction"] for r in rows),
            "out": max(r["out_of_range_fraction"] for r in rows),
            "live": float(np.mean([r["liveliness"] for r in rows])) / ranges.liveliness_median}


# --- main ----------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--data", type=Path,
                   default=Path(os.environ.get("WALKNET_DATA", ROOT.parent / "shared" / "data"))
                   / "bandai")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--quick", action="store_true", help="fewer repeats, shorter rollouts")
    p.add_argument("--windows", type=int, default=2000, help="windows for the one-step error")
    p.add_argument("--minutes", type=float, default=None, help="rollout per corner and setting")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "generation.txt")
    args = p.parse_args(argv)

    import logging

    logging.basicConfig(level=logging.ERROR)  # per-agent re-seed warnings would drown the table
    from walknet.checkpoint import Checkpoint, default_checkpoint_path
    from walknet.corpus import Corpus
    from walknet.evaluation import DataRanges
    from walknet.generator import GeneratorConfig

    torch.set_num_threads(args.threads)
    path = args.checkpoint or default_checkpoint_path()
    ck = Checkpoint.load(path)
    cfg = ck.fcrbm
    G0 = GeneratorConfig().n_gibbs
    repeats = 3 if args.quick else 5
    minutes = args.minutes if args.minutes is not None else (0.25 if args.quick else 1.0)
    buf = io.StringIO()

    def say(line=""):
        print(line)
        buf.write(line + "\n")
        sys.stdout.flush()

    say(f"WalkNet generation benchmark: {path.name} (D={cfg.n_visible}, H={cfg.n_hidden}, "
        f"F={cfg.n_factors}, N={cfg.n_past}, K={cfg.n_context}), default n_gibbs={G0}")
    say(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
        f"{os.cpu_count()} CPU(s) on this machine")
    say()

    t_step, t_dec = single_agent(ck, repeats, 300 if not args.quick else 100)
    say("1. One agent, Generator.step (collapsed form)")
    say(f"   {t_step * 1e3:.3f} ms/frame, of which Pose decoding {t_dec * 1e3:.3f} ms "
        f"({100 * t_dec / t_step:.0f}%)")
    say(f"   paper 6.3 ms: {PAPER_MS / (t_step * 1e3):.1f}x faster; aim {AIM_MS} ms: "
        f"{'met' if t_step * 1e3 <= AIM_MS else 'MISSED'} ({t_step * 1e3 / AIM_MS:.2f} of it)")
    say()

    counts = (1, 10, 100, 300, 1000) if args.quick else (1, 10, 30, 100, 300, 1000, 3000)
    rows, per_dec = batched(ck, counts, repeats)
    say("2. Many agents, BatchGenerator.step (factored form for n > 1) and its FCRBM arithmetic "
        "alone")
    say(f"   {'agents':>7} {'step ms':>9} {'us/agent':>9} {'x realtime':>11} {'FCRBM ms':>9} "
        f"{'us/agent':>9} {'x realtime':>11}")
    for n, t, tm in rows:
        say(f"   {n:>7} {t * 1e3:>9.2f} {t / n * 1e6:>9.1f} {1 / 30 / t:>11.2f} "
            f"{tm * 1e3:>9.3f} {tm / n * 1e6:>9.2f} {1 / 30 / tm:>11.2f}")
    full = agents_at(rows, 1 / 30, 1)
    model_only = agents_at(rows, 1 / 30, 2)
    say(f"   agents at 30 fps: {full:.0f} by BatchGenerator.step with Poses (aim {AIM_AGENTS}: "
        f"{'met' if full >= AIM_AGENTS else 'MISSED'}, {full / AIM_AGENTS:.2f} of it); "
        f"{model_only:.0f} by the FCRBM arithmetic alone")
    say(f"   (one PoseDecoder.step, timed alone: {per_dec * 1e6:.0f} us, i.e. "
        f"{1 / 30 / per_dec:.0f} agents at 30 fps for the decoding by itself)")
    say()

    n_big, t_big, tm_big = rows[-1]
    flops = factored_flops(cfg, G0)
    mm = matmul_rate(n_big, cfg.n_past * cfg.n_visible, 2 * cfg.n_factors, repeats)
    achieved_full = flops * n_big / t_big
    achieved_model = flops * n_big / tm_big
    t1_model = rows[0][2]
    say("3. Arithmetic rate")
    say(f"   generation step: {flops / 1e6:.2f} MFLOP per agent-frame (factored, n_gibbs={G0}); "
        f"{collapsed_flops(cfg, G0) / 1e6:.2f} MFLOP collapsed (one agent)")
    say(f"   torch.matmul ({n_big} x {cfg.n_past * cfg.n_visible}) @ "
        f"({cfg.n_past * cfg.n_visible} x {2 * cfg.n_factors}), same run: {mm / 1e9:.1f} GFLOP/s")
    say(f"   {n_big} agents: {achieved_model / 1e9:.1f} GFLOP/s in the FCRBM arithmetic "
        f"({achieved_model / mm:.2f} of matmul), {achieved_full / 1e9:.2f} GFLOP/s over "
        f"BatchGenerator.step ({achieved_full / mm:.3f})")
    say(f"   one agent (factored): {flops / t1_model / 1e9:.2f} GFLOP/s "
        f"({flops / t1_model / mm:.3f} of matmul: a single frame is latency-bound)")
    say()

    say("4. Gibbs iterations per frame against quality")
    corpus = Corpus.from_folder(args.data, progress=False, skeleton=ck.skeleton.fingerprint())
    rng = np.random.default_rng(0)
    train_w = quality_windows(ck, corpus, args.windows, rng)
    unseen = unseen_windows(ck, corpus, args.data, args.windows, rng)
    ranges = DataRanges.from_corpus(corpus, spec=ck.spec)
    last = lambda w: float(np.mean((w[0][:, -1] - w[1]) ** 2))  # noqa: E731
    say(f"   one-step error: mean squared error per feature (normalised) on {len(train_w[0])} "
        f"training windows and {0 if unseen is None else len(unseen[0])} windows of "
        f"{0 if unseen is None else unseen[3]} unseen takes; "
        f"'repeat the last frame' scores {last(train_w):.4f} / "
        f"{float('nan') if unseen is None else last(unseen):.4f}")
    say(f"   rollouts: {minutes:g} min at 8 corners (valence 0/4 x arousal 0/4 x walk/run); "
        "stable = no re-seed, frozen and out-of-range fractions <= 0.01; live = liveliness "
        "over the data's median")
    say("   (run: windows whose one-step prediction ran away and was replaced by the neutral "
        "frame)")
    say(f"   {'n_gibbs':>7} {'ms/frame':>9} {'train err':>10} {'run':>4} {'unseen err':>11} "
        f"{'run':>4} {'stable':>7} {'reseeds':>8} {'frozen':>7} {'out':>6} {'live':>6}")
    table = []
    for G in GIBBS:
        g = single_agent_time(ck, G, repeats)
        e_train, r_train = one_step_error(ck, train_w, G)
        e_unseen, r_unseen = one_step_error(ck, unseen, G) if unseen is not None else \
            (float("nan"), 0)
        r = rollout(ck, ranges, G, minutes)
        table.append((G, g, e_train, e_unseen, r))
        say(f"   {G:>7} {g * 1e3:>9.3f} {e_train:>10.4f} {r_train:>4} {e_unseen:>11.4f} "
            f"{r_unseen:>4} {r['stable']:>3}/{r['corners']:<3} {r['reseeds']:>8} "
            f"{r['frozen']:>7.3f} {r['out']:>6.3f} {r['live']:>6.2f}")
    stable = [row for row in table if row[4]["stable"] == row[4]["corners"]]
    pool = stable or table
    best = min(pool, key=lambda row: row[3] if math.isfinite(row[3]) else row[2])
    say(f"   lowest unseen error{' among fully stable settings' if stable else ''}: "
        f"n_gibbs={best[0]} ({best[3]:.4f}); default n_gibbs={G0}")

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(buf.getvalue())
    print(f"wrote {args.out}")
    return 0


def single_agent_time(ck, n_gibbs: int, repeats: int) -> float:
    from walknet.descriptor import Descriptor
    from walknet.generator import Generator, GeneratorConfig

    gen = Generator(ck, config=GeneratorConfig(n_gibbs=n_gibbs))
    d = Descriptor()
    return median_time(lambda: gen.step(d), repeats, max(20, 200 // max(1, n_gibbs)))


if __name__ == "__main__":
    sys.exit(main())
