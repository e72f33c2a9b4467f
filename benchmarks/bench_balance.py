"""Balance controller speed: real-time factor of the three tracking modes, and the QP's share.

    python benchmarks/bench_balance.py [--take FILE.bvh.gz] [--seconds 6] [--repeats 3]

1. One character, one core: ``Tracker.run`` on the same take in "pd", "assist" and "balance"
   mode, simulated seconds per wall second (best of ``--repeats``), and balance's ratio to PD's;
   the aim is 10x real time with the solver included. The "live" row is the balance mode fed
   the same take frame by frame, as a generator's stream (``physics.reference.StreamReference``:
   planted frame by frame, no centre-of-mass repair, a reference rebuilt each frame, and
   ``--lookahead`` frames taken ahead of the figure, none by default).
2. Inside balance mode: the QP solve time per control step (mean, 95th percentile, max), solves
   per simulated second, and the share of the run they take; and the time budget per simulated
   second (``time_budget``): the whole-take repair, the condensed QP itself, building its rows,
   and the rest (physics, the servo, the reference), against the 100 ms that 10x allows.
3. The condensed QP on one recorded controller state, solver against solver (casadi plugins):
   microseconds per solve, best of 3.

With ``--table TAKE ...`` it instead tracks each take whole in the three modes (with no QP time
limit, so that the machine's load cannot change who falls) and prints the
comparison the balance issue asks for: survival (time to the first fall) and falls (``drift``:
how many of them were path drift, the figure upright but 0.5 m off the reference's path), MPJPE,
foot sliding of the kinematic input and of the physics output, penetration, assist share,
real-time factor and the stance anchoring's path repair (``path``: cm/s by which the
reference's path was moved so that its standing foot neither slides nor hovers,
physics/anchor.py; balance mode only), how far the balance mode moved its reference to
follow the walker's standing feet (``follow``: the largest floor-plane offset, cm;
BalanceConfig.follow_stance) and the MPJPE before that move (``global``: against the
reference where the input put it, the walker's path error included) and the root-relative
one (``local``: each frame's joints about its own root in both, the pose error without the
path's), what the repaired reference asks of its feet (``edge``: the share of its planted
frames in which the touching sole corners span no polygon, a sole on an edge or a corner;
``CoP out``: how far, cm, the centre of pressure its centre of mass needs lies outside the
touching soles in the others; balance mode on a whole take only,
``MotionReference.support_check``), the balance controller's margin (``CP med`` and ``CP p95``:
how far, cm, the walker's capture point was from the reference's over the solves, median and
95th percentile; ``limit``: the share of swing-foot solves whose capture-point step reached
``BalanceConfig.step_limit``; ``held``: the share of solves whose centre-of-mass feedback
``BalanceConfig.com_feedback_limit`` held, and ``ask``, that feedback's median floor-plane
demand before the limit, m/s^2; ``BalanceStats``), plus a push test
(``--push N``: N newtons for 0.2 s on the pelvis from the side and from behind, 1 s into the
take).

With ``--generated`` it tracks walks of the shipped checkpoint
(``walknet/data/default.safetensors``, or ``--checkpoint``) in balance mode (``--mode`` picks
another) and prints the same columns plus the generator's re-seeds: ``--seconds`` of the
default descriptor, of the corners of the labels' training range (valence and arousal 1 and
3), of the corners of the whole descriptor space (valence and arousal in {0, 4}, direction in
{-1, 0, 1}; walk and run), of each signature, and one affect transition. The generator runs
first and its whole walk is the reference, as for a recorded take; ``--stream`` instead feeds
it live, frame by frame (no lookahead, as ``physics.tracking.GeneratorReference`` does). A
fall there is the tracker's usual one (mean joint deviation from the kinematic input over
``fall_distance``, or the root too low).

``--hz A,B,...`` sets the balance controller's rate(s), each ``HZ`` or ``HZ/KP/KD`` with the
servo gains that hold a plan between solves (a lower rate holds each plan longer): the speed run
prints one balance row per rate side by side (``--hz 100,50/200/30``: the default against the
faster setting the balance issue measured); the tables use the first. ``--foot-lock`` turns on
the foot-lock reference repair (``RepairConfig.foot_lock``) for the tables, ``--pose-smoothing
SECONDS`` the pose smoothing of whole takes (``RepairConfig.pose_smoothing_s``). ``--set
NAME=VALUE[,...]`` overrides BalanceConfig fields in every balance run (``--set
com_feedback_limit=6``), as ``bench_balance_settings.py --set`` does for its comparisons.

Without ``--take`` a procedural walk on the synthetic skeleton is used (no ../shared needed).
BLAS is held to one thread, as the controller itself does. Other processes on the machine move
the timings; the ratios printed beside them come from the same run, and "CPU-time x" (simulated
seconds per second of the run's own CPU time) moves less.
"""
from __future__ import annotations

import argparse
import math
import logging
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from physics.balance import BalanceConfig, limit_blas_threads
from physics.mjcf import build_humanoid, find_model
from physics.qp import SOLVERS, CondensedQP
from physics.repair import RepairConfig
from physics.tracking import Tracker, TrackerConfig
from walknet.bvh import read_bvh
from walknet.synthetic import make_walk

MODES = ("pd", "assist", "balance")
AIM = 10.0


@dataclass(frozen=True)
class Variant:
    """The balance mode as this run sets it beyond the defaults (the command-line switches)."""

    foot_lock: bool = False       # --foot-lock: the reference repair holds planted feet
    lookahead: int = 0            # --lookahead: frames a live stream runs ahead
    pose_smoothing: float = 0.0   # --pose-smoothing: seconds (RepairConfig.pose_smoothing_s)

    def describe(self) -> str:
        return (f"{', foot lock' if self.foot_lock else ''}"
                f"{f', pose smoothing {self.pose_smoothing:g} s' if self.pose_smoothing else ''}")


def parse_rate(text: str) -> dict:
    """``HZ`` or ``HZ/KP/KD`` (see --hz) as BalanceConfig keywords; ValueError when malformed."""
    parts = [float(x) for x in text.split("/")]
    if len(parts) not in (1, 3):
        raise ValueError(text)
    out = {"control_hz": parts[0]}
    if len(parts) == 3:
        out.update(servo_kp=parts[1], servo_kd=parts[2])
    return out


def settable(cls) -> dict[str, type]:
    """The numeric and on/off fields of a config dataclass, by name."""
    defaults = cls()
    return {f.name: type(getattr(defaults, f.name)) for f in fields(cls)
            if type(getattr(defaults, f.name)) in (float, bool)}


def parse_setting(text: str) -> dict:
    """``a=1,b=0.3`` as BalanceConfig / RepairConfig keywords; ValueError for unknown names,
    fields that are neither numbers (rates, gains, weights) nor switches, or bad values."""
    known = {**settable(BalanceConfig), **settable(RepairConfig), "anchor_stance": bool}
    out = {}
    for item in filter(None, text.split(",")):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in known:
            raise ValueError(f"{item!r}: expected NAME=VALUE with NAME a numeric or on/off "
                             "BalanceConfig or RepairConfig field, or anchor_stance")
        if known[name] is bool:
            if value.strip() not in ("0", "1"):
                raise ValueError(f"{item!r}: {name} is a switch, 0 or 1")
            out[name] = value.strip() == "1"
        else:
            out[name] = float(value)
    return out


def mode_config(mode: str, rate: dict | None = None, offline: bool = False,
                variant: Variant = Variant()) -> TrackerConfig:
    """The tracker's config for ``mode``; ``rate`` BalanceConfig keywords (None: defaults).
    ``offline``: no QP time limit, so that survival does not depend on the machine's load (the
    limit's PD fallback is a real-time safeguard; the tables run offline, as the report does).
    ``variant``: the balance mode's switches of this run."""
    cfg = TrackerConfig(mode=mode)
    if mode == "balance" and (rate or offline or variant.lookahead):
        cfg.balance = BalanceConfig(**(rate or {}), **({"solve_timeout_s": math.inf}
                                                        if offline else {}),
                                    stream_lookahead=variant.lookahead)
    if mode == "balance" and (variant.foot_lock or variant.pose_smoothing):
        cfg.repair = RepairConfig(foot_lock=variant.foot_lock,
                                  pose_smoothing_s=variant.pose_smoothing)
    return cfg


def take_and_model(path: Path | None, seconds: float):
    if path is None:
        walk = make_walk(seconds=seconds)
        return "synthetic walk", walk, build_humanoid(walk.skeleton, None, walk)
    motion = read_bvh(path).resample(30.0)
    motion = motion.slice(0, int(round(seconds * 30)) + 1)
    model = find_model(motion.skeleton)
    if model is None:
        model = build_humanoid(motion.skeleton, None, motion)
    return path.name, motion, str(model) if isinstance(model, Path) else model


class _Replay:
    """A Motion handed to the tracker frame by frame, as a live stream (which the tracker may
    take ahead of the figure, BalanceConfig.stream_lookahead)."""

    def __init__(self, motion):
        # Not ``.motion``: the tracker takes a reference with one for a whole Motion.
        self._motion, self.skeleton, self.fps = motion, motion.skeleton, float(motion.fps)
        self._i = 0

    def step(self):
        pose = self._motion.frame(min(self._i, self._motion.num_frames - 1))
        self._i += 1
        return pose


def tracker_for(model, motion, mode: str, config: TrackerConfig):
    """(Tracker of ``motion`` under ``config``, the max_frames to run it for); mode "live": fed
    frame by frame as a stream, which runs as many frames as the take has."""
    live = mode == "live"
    return (Tracker(model, _Replay(motion) if live else motion, config),
            motion.num_frames - 1 if live else None)


def run_mode(model, motion, mode: str, repeats: int, rate: dict | None = None,
             stream: bool = False, variant: Variant = Variant()):
    best = None
    for _ in range(repeats):
        tracker, frames = tracker_for(model, motion, "live" if stream else mode,
                                      mode_config(mode, rate, variant=variant))
        cpu = time.thread_time()
        result = tracker.run(max_frames=frames)
        tracker.cpu_s = time.thread_time() - cpu   # this thread's CPU time: robust to load
        if best is None or result.realtime_factor > best[0].realtime_factor:
            best = (result, tracker)
    return best


def time_budget(result, tracker) -> str:
    """Where a balance run's wall time went, per simulated second: the repair of the whole
    reference, the condensed QP (physics.qp: KKT solve, reduction, solver), building the QP's
    rows (the control steps' time less the QP's), and the rest (physics steps, the servo that
    holds each plan, the reference and fall checks); against the 1000 / AIM ms that AIM x
    real time allows."""
    st = tracker.controller.stats
    per_s = 1e3 / max(result.duration_s, 1e-9)
    parts = {"repair": tracker.repair_s, "QP": st.qp_time_s,
             "rows": st.solve_time_s - st.qp_time_s,
             "rest": result.wall_s - tracker.repair_s - st.solve_time_s}
    return (f"per simulated second {per_s * result.wall_s:.0f} ms ({1e3 / AIM:.0f} ms for "
            f"{AIM:g}x): " + ", ".join(f"{k} {per_s * v:.0f}" for k, v in parts.items()))


def noslip_cost(model, motion, repeats: int) -> list[str]:
    """Real-time factors of PD and balance with MuJoCo's noslip pass as the model sets it
    (HumanoidConfig.noslip_iterations) and switched off, the four runs alternated ``repeats``
    times in this process and the best of each kept, so the machine's load falls on both."""
    best: dict = {}
    iterations = None
    for _ in range(repeats):
        for mode in ("pd", "balance"):
            for off in (False, True):
                tracker = Tracker(model, motion, mode_config(mode))
                if off:
                    tracker.model.opt.noslip_iterations = 0
                else:
                    iterations = tracker.model.opt.noslip_iterations
                best[mode, off] = max(best.get((mode, off), 0.0), tracker.run().realtime_factor)
    return [f"  {mode:8s} noslip {iterations}: {best[mode, False]:5.1f}x, off: "
            f"{best[mode, True]:5.1f}x, ratio {best[mode, False] / best[mode, True]:.2f}"
            for mode in ("pd", "balance")]


def solver_table(tracker, repeats: int = 200) -> list[tuple[str, float, str]]:
    """Re-solve one controller state's condensed QP with each available casadi plugin."""
    import casadi as ca

    ctrl = tracker.controller.controller
    captured = {}
    original = ctrl.qp.solve

    def capture(*args):
        captured["args"] = args
        return original(*args)

    ctrl.qp.solve = capture
    ctrl.solve(tracker.data, tracker.controller.reference_at(tracker.time))
    ctrl.qp.solve = original
    args = captured["args"]
    rows = []
    for name in SOLVERS:
        if not ca.has_conic(name):
            continue
        qp = CondensedQP(name, ctrl.config.w_acc, ctrl.config.w_force, timeout_s=1.0)
        res = qp.solve(*args)
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            for _ in range(repeats):
                res = qp.solve(*args)
            best = min(best, (time.perf_counter() - t) / repeats)
        rows.append((name, best * 1e6, "ok" if res.ok else res.message))
    return rows


def table_row(result, tracker) -> dict:
    from physics import metrics

    sk = result.kinematic.skeleton
    kin = metrics.motion_metrics(result.kinematic.world_positions(), sk, 30.0)
    sim_pos = result.physics.world_positions()
    phys = metrics.motion_metrics(sim_pos, sk, 30.0)
    return {
        "survival_s": metrics.survival_time(result.fall_times, result.duration_s),
        "falls": result.falls,
        "drift": result.fall_reasons.count("path drift"),
        "mpjpe_cm": metrics.mpjpe_cm(sim_pos, result.placed.world_positions()),
        "mpjpe_local_cm": metrics.root_relative_mpjpe_cm(
            sim_pos, result.placed.world_positions(), sk.root_index()),
        "mpjpe_global_cm": metrics.mpjpe_cm(
            sim_pos, result.placed.world_positions() - result.follow[:, None]),
        "follow_max_cm": metrics.path_repair(result.follow, 30.0)["max_cm"],
        "slide_kin": kin.foot_slide_cm_s, "slide_phys": phys.foot_slide_cm_s,
        "pen_cm": phys.penetration_cm, "pen_max_cm": phys.penetration_max_cm,
        "assist": metrics.assist_share(result.assist_force if len(result.assist_force) else [0.0],
                                       tracker.humanoid.total_mass),
        "rtf": result.realtime_factor, "duration_s": result.duration_s,
        "path_cm_s": metrics.path_repair(result.anchor, 30.0)["speed_cm_s"],
        **reference_support(tracker),
        **balance_margin(tracker),
    }


def balance_margin(tracker) -> dict:
    """The balance controller's margin (``BalanceStats``): ``cp_median_cm`` and ``cp_p95_cm``,
    how far its capture point was from the reference's over the solves; ``at_limit``, the
    share of its swing-foot solves whose capture-point step reached ``step_limit``; ``held``,
    the share of its solves whose centre-of-mass feedback ``com_feedback_limit`` held, and
    ``ask``, that feedback's median floor-plane demand before the limit (m/s^2). NaN in the
    other modes."""
    stats = getattr(tracker.controller, "stats", None)
    d = stats.to_dict() if stats is not None else {}
    cp = d.get("capture_error_cm") or {"median": None, "p95": None}
    values = {"cp_median_cm": cp["median"], "cp_p95_cm": cp["p95"],
              "at_limit": d.get("steps_at_limit_fraction"),
              "held": d.get("feedback_held_fraction"), "ask": d.get("com_demand_median")}
    return {k: float("nan") if v is None else v for k, v in values.items()}


def margin_ranking(rows: list[dict]) -> str:
    """How the walks' falls rank with their capture-point errors (Spearman), as a sentence; ''
    where fewer than five walks have both, or the falls do not vary."""
    from scipy.stats import spearmanr

    falls = np.array([r["falls"] for r in rows], float)
    out = []
    for key, what in (("cp_median_cm", "median"), ("cp_p95_cm", "95th percentile")):
        x = np.array([r[key] for r in rows], float)
        ok = np.isfinite(x)
        if ok.sum() >= 5 and np.ptp(falls[ok]) > 0 and np.ptp(x[ok]) > 0:
            out.append(f"{what} {spearmanr(x[ok], falls[ok])[0]:.2f}")
    return ("; falls rank with the capture-point error's " + ", ".join(out) + " (Spearman)"
            if out else "")


def reference_support(tracker) -> dict:
    """The balance mode's repaired whole-take reference against what its feet can carry
    (``MotionReference.support_check``): ``edge``, the share of its planted frames standing on
    a sole's edge or corner, and ``cop_out``, how far (cm, mean) the centre of pressure its
    centre of mass needs lies outside the touching soles in the others. NaN in the other modes
    and for a live stream."""
    check = getattr(tracker.controller, "support_check", lambda: None)()
    if check is None:
        return {"edge": float("nan"), "cop_out_cm": float("nan")}
    return {"edge": check.unsupported, "cop_out_cm": check.cop_out_cm}


def push_directions(motion) -> dict[str, np.ndarray]:
    """Unit floor-plane vectors (MuJoCo frame) "side" and "behind" a walk: the reference's own
    direction of travel over its first second decides which axis is behind."""
    from physics.frames import vec_to_mj

    p = motion.world_positions()[:, motion.skeleton.root_index()]
    fwd = vec_to_mj(p[min(30, len(p) - 1)] - p[0])
    fwd[2] = 0.0
    fwd /= max(np.linalg.norm(fwd), 1e-9)
    return {"side": np.array([-fwd[1], fwd[0], 0.0]), "behind": fwd}


def pushed(model, motion, mode: str, force, start_s: float = 1.0, length_s: float = 0.2,
           rate: dict | None = None, config: TrackerConfig | None = None,
           variant: Variant = Variant()):
    """Track ``motion`` with ``force`` (N, MuJoCo frame) on the root for ``length_s`` from
    ``start_s``; the tracker afterwards. ``config``: the TrackerConfig (default
    ``mode_config(mode, rate, offline=True, variant=variant)``). Mode "live": balance, fed as a
    stream."""
    tracker, _ = tracker_for(model, motion, mode, config or mode_config(
        "balance" if mode == "live" else mode, rate, offline=True, variant=variant))
    a, b = int(round(start_s * 30)), int(round((start_s + length_s) * 30))
    for i in range(motion.num_frames - 1):
        tracker.data.xfrc_applied[tracker.root_body, :3] = force if a <= i < b else 0.0
        tracker.step()
    return tracker


def run_table(takes: list[Path], push: float, rate: dict | None = None,
              live: bool = False, variant: Variant = Variant()) -> None:
    """The per-take comparison; ``live`` adds the balance mode fed each take frame by frame as
    a stream (mode "live")."""
    modes = MODES + (("live",) if live else ())
    header = (f"{'take':44s} {'mode':8s} {'survival':>9s} {'falls':>5s} {'drift':>5s} "
              f"{'MPJPE':>7s} "
              f"{'slide kin':>9s} {'slide phys':>10s} {'ratio':>6s} {'pen':>5s} {'pen max':>7s} "
              f"{'assist':>6s} {'RT x':>5s} {'path':>5s} {'follow':>6s} {'global':>7s} "
              f"{'local':>6s} {'edge':>5s} {'CoP out':>7s} {MARGIN_HEADER}")
    print(header)
    rows = {mode: [] for mode in modes}
    pushes = {mode: [] for mode in modes}
    for path in takes:
        motion = read_bvh(path).resample(30.0)
        model = find_model(motion.skeleton) or build_humanoid(motion.skeleton, None, motion)
        model = str(model) if isinstance(model, Path) else model
        for mode in modes:
            tracker, frames = tracker_for(model, motion, mode, mode_config(
                "balance" if mode == "live" else mode, rate, offline=True, variant=variant))
            r = table_row(tracker.run(max_frames=frames), tracker)
            rows[mode].append(r)
            print(f"{path.name[:44]:44s} {mode:8s} {r['survival_s']:5.1f}/{r['duration_s']:<3.0f}"
                  f" {r['falls']:5d} {r['drift']:5d} {r['mpjpe_cm']:6.1f}c "
                  f"{r['slide_kin']:9.1f} "
                  f"{r['slide_phys']:10.1f} {r['slide_phys'] / r['slide_kin']:6.2f} "
                  f"{r['pen_cm']:5.2f} {r['pen_max_cm']:7.2f} {r['assist']:6.2f} {r['rtf']:5.1f}"
                  f" {r['path_cm_s']:5.1f} {r['follow_max_cm']:5.0f}c {r['mpjpe_global_cm']:6.1f}c"
                  f" {r['mpjpe_local_cm']:5.1f}c {100 * r['edge']:4.0f}% {r['cop_out_cm']:6.1f}c"
                  f" {_margin_columns(r)}", flush=True)
        if push > 0:
            directions = push_directions(motion)
            for mode in modes:
                out = []
                for name, d in directions.items():
                    tr = pushed(model, motion, mode, push * d, rate=rate, variant=variant)
                    pushes[mode].append(tr.falls == 0)
                    first = tr.fall_times[0] if tr.fall_times else None
                    out.append(f"{name}: {tr.falls} falls"
                               + (f" (first {first:.1f} s)" if first is not None else ""))
                print(f"{'  push %g N x 0.2 s at 1 s' % push:44s} {mode:8s} " + ", ".join(out),
                      flush=True)
    print(f"\nsummary over {len(takes)} take(s):")
    for mode in modes:
        print("  " + summary_line(mode, rows[mode], pushes[mode]))


MARGIN_HEADER = f"{'CP med':>6s} {'CP p95':>6s} {'limit':>5s} {'held':>5s} {'ask':>5s}"


def _margin_columns(r: dict) -> str:
    return (f"{r['cp_median_cm']:5.1f}c {r['cp_p95_cm']:5.1f}c {100 * r['at_limit']:4.0f}%"
            f" {100 * r['held']:4.0f}% {r['ask']:5.1f}")


def summary_line(mode: str, rows: list[dict], pushes: list[bool]) -> str:
    """One mode's aggregate: walks tracked without a fall, MPJPE, sliding, assist, speed."""
    if not rows:
        return f"{mode}: no takes"
    mp = np.array([r["mpjpe_cm"] for r in rows])
    local = np.array([r["mpjpe_local_cm"] for r in rows])
    kin = np.array([r["slide_kin"] for r in rows])
    phys = np.array([r["slide_phys"] for r in rows])
    both = np.isfinite(kin) & np.isfinite(phys)
    line = (f"{mode:8s} {sum(r['falls'] == 0 for r in rows)}/{len(rows)} without a fall "
            f"({sum(r['falls'] for r in rows)} falls, {sum(r['drift'] for r in rows)} of them "
            f"path drift: upright, off the reference's path); MPJPE median "
            f"{np.median(mp):.1f} cm, "
            f"max {mp.max():.1f}, under 5 cm on {int((mp < 5).sum())} (global, before following "
            f"the walker: median {np.median([r['mpjpe_global_cm'] for r in rows]):.1f} cm; "
            f"root-relative: median {np.median(local):.1f} cm, max {local.max():.1f}, under 5 cm "
            f"on {int((local < 5).sum())}); "
            f"sliding median kinematic "
            f"{np.median(kin[both]):.1f} -> physics {np.median(phys[both]):.1f} cm/s (physics "
            f"lower on {int((phys[both] < kin[both]).sum())} of {int(both.sum())}); "
            f"penetration max "
            f"{max(r['pen_max_cm'] for r in rows):.2f} cm; assist median "
            f"{np.median([r['assist'] for r in rows]):.2f} m g; real time x median "
            f"{np.median([r['rtf'] for r in rows]):.1f}")
    edge = [r["edge"] for r in rows]
    if np.isfinite(edge).any():
        line += (f"; reference on a sole edge in a median {100 * np.nanmedian(edge):.0f}% of its "
                 f"planted frames (max {100 * np.nanmax(edge):.0f}%), centre of pressure outside "
                 f"the soles by a median {np.nanmedian([r['cop_out_cm'] for r in rows]):.2f} cm")
    cp = [r["cp_median_cm"] for r in rows]
    if np.isfinite(cp).any():
        line += (f"; capture point off the reference's by a median {np.nanmedian(cp):.1f} cm "
                 f"(95th percentiles' median "
                 f"{np.nanmedian([r['cp_p95_cm'] for r in rows]):.1f} cm), steps at the limit "
                 f"in a median {100 * np.nanmedian([r['at_limit'] for r in rows]):.0f}%, the "
                 f"centre of mass's feedback held in a median "
                 f"{100 * np.nanmedian([r['held'] for r in rows]):.0f}% of solves"
                 + margin_ranking(rows))
    if pushes:
        line += f"; pushes survived {sum(pushes)}/{len(pushes)}"
    return line


def sliding_split(rows: list[dict]) -> str:
    """How the walks' falls go with their kinematic input's foot sliding (cm/s): the range of
    input sliding among the walks without a fall and among those that fell, and Spearman's rank
    correlation of falls with input sliding (a generator whose feet skate gives the physics a
    reference no foot on the floor can follow)."""
    from scipy.stats import spearmanr

    kin = np.array([r["slide_kin"] for r in rows], float)
    falls = np.array([r["falls"] for r in rows], float)
    ok = np.isfinite(kin)
    kin, falls = kin[ok], falls[ok]
    parts = []
    for what, sel in (("without a fall", falls == 0), ("that fell", falls > 0)):
        if sel.any():
            parts.append(f"the {int(sel.sum())} walks {what} {kin[sel].min():.1f}-"
                         f"{kin[sel].max():.1f} cm/s")
    line = "; kinematic input's foot sliding: " + ", ".join(parts)
    if len(kin) > 2 and np.ptp(kin) > 0 and np.ptp(falls) > 0:
        rho, p = spearmanr(kin, falls)
        line += f" (falls against it: Spearman rho {rho:.2f}, p {p:.1g})"
    return line


def generated_cases(seconds: float) -> list[tuple[str, list]]:
    """(name, per-frame descriptors) at 30 fps: the descriptor space's corners and one affect
    transition (sad and slow to happy and excited, blended over 1 s half-way), after the default
    descriptor and the corners of the labels' training range."""
    from walknet.descriptor import Descriptor

    n = int(round(seconds * 30))
    # The default descriptor, and the corners of the range the labels span in training (1..3),
    # for comparison with the corners of the whole space (0..4), which the model extrapolates to.
    cases = [("walk v2 a2 dir+0 (default)", [Descriptor()] * n)]
    for v in (1.0, 3.0):
        for a in (1.0, 3.0):
            cases.append((f"walk v{v:g} a{a:g} dir+0", [Descriptor(valence=v, arousal=a)] * n))
    for fn in ("walk", "run"):
        for v in (0.0, 4.0):
            for a in (0.0, 4.0):
                for d in ((-1.0, 0.0, 1.0) if fn == "walk" else (0.0,)):
                    desc = Descriptor(direction=d, valence=v, arousal=a, function={fn: 1.0})
                    cases.append((f"{fn} v{v:g} a{a:g} dir{d:+g}", [desc] * n))
    for sig in ("feminine", "masculine", "youthful", "elderly"):
        cases.append((f"walk {sig}", [Descriptor(signature={sig: 1.0})] * n))
    blend = np.clip((np.arange(n) - n / 2) / 30.0 + 0.5, 0.0, 1.0)
    cases.append(("walk v0 a0 -> v4 a4", [Descriptor(valence=4 * u, arousal=4 * u) for u in blend]))
    return cases


class _Scripted:
    """A live generator stream whose descriptor follows a per-frame script (the tracker sees
    one frame at a time, as from physics.tracking.GeneratorReference)."""

    def __init__(self, generator, descriptors: list):
        self.generator, self.descriptors = generator, descriptors
        self.skeleton, self.fps = generator.skeleton, float(generator.fps)
        self._i = 0

    def step(self):
        d = self.descriptors[min(self._i, len(self.descriptors) - 1)]
        self._i += 1
        return self.generator.step(d)


def run_generated(seconds: float, stream: bool, rate: dict | None, mode: str = "balance",
                  checkpoint: Path | None = None, bound_gains: bool = True,
                  variant: Variant = Variant()) -> None:
    """``mode`` on a checkpoint's walks (see the module docstring)."""
    from walknet.bvh import Motion
    from walknet.checkpoint import Checkpoint, default_checkpoint_path
    from walknet.generator import Generator, GeneratorConfig

    ck = Checkpoint.load(checkpoint or default_checkpoint_path())
    gen = Generator(ck, config=GeneratorConfig(bound_gains=bound_gains))
    model = find_model(gen.skeleton) or build_humanoid(gen.skeleton, None, None)
    model = str(model) if isinstance(model, Path) else model
    print(f"generated walks of {checkpoint or 'the shipped checkpoint'}, {seconds:g} s each, "
          f"{mode} mode"
          f" ({'live stream' if stream else 'whole walk as reference'}"
          f"{variant.describe()})")
    print(f"{'descriptor':26s} {'survival':>9s} {'falls':>5s} {'drift':>5s} {'MPJPE':>7s} "
          f"{'slide kin':>9s} "
          f"{'slide phys':>10s} {'ratio':>6s} {'pen':>5s} {'pen max':>7s} {'assist':>6s} "
          f"{'RT x':>5s} {'reseeds':>7s} {'path':>5s} {'follow':>6s} {'global':>7s} "
          f"{'local':>6s} {'edge':>5s} {'CoP out':>7s} {MARGIN_HEADER}")
    totals = []
    for name, descs in generated_cases(seconds):
        gen.reset()
        reseeds = gen.reseeds
        if stream:
            reference = _Scripted(gen, descs)
            tracker = Tracker(model, reference, mode_config(mode, rate, offline=True,
                                                            variant=variant))
            result = tracker.run(max_frames=len(descs) - 2)
        else:
            motion = Motion.from_poses([gen.step(d) for d in descs], gen.fps, name)
            tracker = Tracker(model, motion, mode_config(mode, rate, offline=True,
                                                         variant=variant))
            result = tracker.run()
        r = table_row(result, tracker)
        totals.append(r)
        print(f"{name:26s} {r['survival_s']:5.1f}/{r['duration_s']:<3.0f} {r['falls']:5d} "
              f"{r['drift']:5d} {r['mpjpe_cm']:6.1f}c {r['slide_kin']:9.1f} "
              f"{r['slide_phys']:10.1f} "
              f"{r['slide_phys'] / max(r['slide_kin'], 1e-9):6.2f} {r['pen_cm']:5.2f} "
              f"{r['pen_max_cm']:7.2f} {r['assist']:6.2f} {r['rtf']:5.1f} "
              f"{gen.reseeds - reseeds:7d} {r['path_cm_s']:5.1f} {r['follow_max_cm']:5.0f}c "
              f"{r['mpjpe_global_cm']:6.1f}c {r['mpjpe_local_cm']:5.1f}c {100 * r['edge']:4.0f}% "
              f"{r['cop_out_cm']:6.1f}c {_margin_columns(r)}", flush=True)
    whole = sum(r["falls"] == 0 for r in totals)
    print(f"{whole} of {len(totals)} walks tracked to the end without a fall "
          f"({sum(r['drift'] for r in totals)} of {sum(r['falls'] for r in totals)} falls path "
          f"drift); MPJPE under 5 cm "
          f"in {sum(r['mpjpe_cm'] < 5 for r in totals)}, median "
          f"{np.median([r['mpjpe_cm'] for r in totals]):.1f} cm (global "
          f"{np.median([r['mpjpe_global_cm'] for r in totals]):.1f} cm, root-relative "
          f"{np.median([r['mpjpe_local_cm'] for r in totals]):.1f} cm); median sliding ratio "
          f"{np.nanmedian([r['slide_phys'] / max(r['slide_kin'], 1e-9) for r in totals]):.2f}"
          f"; reference on a sole edge in a median "
          f"{100 * np.nanmedian([r['edge'] for r in totals]):.0f}% of its planted frames, centre "
          f"of pressure outside the soles by a median "
          f"{np.nanmedian([r['cop_out_cm'] for r in totals]):.2f} cm; capture point off the "
          f"reference's by a median {np.nanmedian([r['cp_median_cm'] for r in totals]):.1f} cm"
          f", the centre of mass's feedback held in a median "
          f"{100 * np.nanmedian([r['held'] for r in totals]):.0f}% of solves"
          + sliding_split(totals) + margin_ranking(totals))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--take", type=Path, default=None, help="a BVH take (default: synthetic)")
    ap.add_argument("--seconds", type=float, default=6.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3, help="runs per mode (best is kept)")
    ap.add_argument("--table", type=Path, nargs="+", default=None,
                    help="track these takes whole in every mode and print the comparison")
    ap.add_argument("--lookahead", type=int, default=0, metavar="FRAMES",
                    help="live streams (--stream, --live, the speed run's live row) run this many "
                         "frames ahead of the figure (BalanceConfig.stream_lookahead; default 0)")
    ap.add_argument("--live", action="store_true",
                    help="with --table: add the balance mode fed each take live, as a stream")
    ap.add_argument("--push", type=float, default=150.0,
                    help="with --table: push force in N (0: no push test)")
    ap.add_argument("--generated", action="store_true",
                    help="track the default checkpoint's walks in balance mode (--seconds each)")
    ap.add_argument("--stream", action="store_true",
                    help="with --generated: feed the generator live (no lookahead)")
    ap.add_argument("--hz", type=str, default=None,
                    help="balance control rate(s), comma-separated HZ or HZ/KP/KD (servo gains); "
                         "default: the config's")
    ap.add_argument("--set", dest="setting", default="", metavar="NAME=VALUE[,...]",
                    help="balance mode: BalanceConfig fields overridden beyond the defaults "
                         "(numbers, or 0/1 for switches), e.g. com_feedback_limit=6")
    ap.add_argument("--mode", default="balance", choices=("pd", "assist", "balance"),
                    help="with --generated: the tracking mode (default balance)")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="with --generated: the checkpoint (default the shipped one)")
    ap.add_argument("--foot-lock", action="store_true",
                    help="balance mode with the foot-lock reference repair")
    ap.add_argument("--pose-smoothing", type=float, default=0.0, metavar="SECONDS",
                    help="balance mode on whole takes: smooth the reference's pose over time "
                         "first (RepairConfig.pose_smoothing_s; default 0, off)")
    ap.add_argument("--noslip-cost", action="store_true",
                    help="also time PD and balance with MuJoCo's noslip pass off, alternated "
                         "with the model's setting (single-take run only)")
    ap.add_argument("--unbounded-gains", action="store_true",
                    help="with --generated: GeneratorConfig(bound_gains=False)")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.pose_smoothing) and args.pose_smoothing >= 0):
        ap.error(f"--pose-smoothing must be 0 or more seconds, got {args.pose_smoothing}")
    if not 0 <= args.lookahead <= 30:
        ap.error(f"--lookahead must be 0 to 30 frames, got {args.lookahead}")
    variant = Variant(args.foot_lock, args.lookahead, args.pose_smoothing)
    logging.basicConfig(level=logging.WARNING)
    limit_blas_threads(1)
    try:
        rates = [parse_rate(x) for x in args.hz.split(",")] if args.hz else [None]
    except ValueError:
        ap.error(f"--hz takes comma-separated HZ or HZ/KP/KD, got {args.hz!r}")
    try:
        setting = parse_setting(args.setting)
    except ValueError as err:
        ap.error(f"--set: {err}")
    # The QP time limit is the tables' own (offline: none); the rest is bench_balance_settings'.
    foreign = sorted(name for name in setting
                     if name not in settable(BalanceConfig) or name == "solve_timeout_s")
    if foreign:
        ap.error(f"--set takes BalanceConfig fields other than solve_timeout_s here, not "
                 f"{', '.join(foreign)} (RepairConfig and anchor_stance: "
                 "bench_balance_settings.py)")
    if setting:
        rates = [{**(r or {}), **setting} for r in rates]
    if args.generated:
        run_generated(args.seconds, args.stream, rates[0], args.mode, args.checkpoint,
                      not args.unbounded_gains, variant)
        return 0
    if args.table:
        run_table(args.table, args.push, rates[0], args.live, variant)
        return 0

    label, motion, model = take_and_model(args.take, args.seconds)
    print(f"take: {label}, {motion.num_frames / 30.0:.1f} s at 30 fps\n")
    print(f"{'mode':24s} {'real-time x':>12s} {'vs pd':>7s} {'CPU-time x':>11s} {'falls':>6s}")
    runs = [(mode, None) for mode in MODES if mode != "balance"]
    runs += [("balance", i) for i in range(len(rates))] + [("stream", 0)]
    results = {run: run_mode(model, motion, "balance" if run[0] == "stream" else run[0],
                             args.repeats, None if run[1] is None else rates[run[1]],
                             stream=run[0] == "stream", variant=variant) for run in runs}
    pd_rtf = results[("pd", None)][0].realtime_factor
    for (mode, _), (r, tr) in results.items():
        c = tr.controller.controller.config if mode in ("balance", "stream") else None
        label = mode if c is None else f"balance@{c.control_hz:g}/{c.servo_kp:g}/{c.servo_kd:g}"
        if mode == "stream":
            label = f"{label} live"
        print(f"{label:24s} {r.realtime_factor:12.1f} {r.realtime_factor / pd_rtf:7.2f} "
              f"{r.duration_s / max(tr.cpu_s, 1e-9):11.1f} {r.falls:6d}")
    for i in range(len(rates)):
        result, tracker = results[("balance", i)]
        st = tracker.controller.stats
        control_hz = tracker.controller.controller.config.control_hz
        print(f"\nbalance at {control_hz:g} Hz reaches {result.realtime_factor:.1f}x real time "
              f"({'meets' if result.realtime_factor >= AIM else 'misses'} the {AIM:g}x aim)")
        per_s = st.solves / max(result.duration_s, 1e-9)
        print(f"QP solves: {st.solves} ({per_s:.0f} per simulated s), mean "
              f"{st.mean_solve_ms:.2f} ms, "
              f"p95 {1e3 * np.percentile(st.solve_times.values(), 95):.2f} ms, "
              f"max {1e3 * st.max_solve_time_s:.2f} ms, "
              f"{100 * st.solve_time_s / max(result.wall_s, 1e-9):.0f}% of the run; "
              f"{st.failures} failures")
        print(time_budget(result, tracker))

    print("\ncondensed QP of one state, by solver (best of 3):")
    rows = solver_table(tracker)
    base = dict((n, us) for n, us, _ in rows).get("daqp")
    for name, us, status in rows:
        ratio = f"{us / base:6.2f}x daqp" if base else ""
        print(f"  {name:8s} {us:9.0f} us  {ratio}  {status}")
    if args.noslip_cost:
        print(f"\nthe noslip pass's cost (best of {args.repeats}, alternated):")
        print("\n".join(noslip_cost(model, motion, args.repeats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
