"""The foot-sliding study of ``walknet report``: kinematic against physics-tracked output.

The grid (:func:`study_grid`) asks the checkpoint for the nine affect zones of the paper's
Figure 1 (the calm corner, high valence and low arousal, has no take and is marked unseen), for
straight walks and gentle and sharp turns both ways, for every pure signature and one blend, for
walking and running, and for two affect transitions (sad to happy, as ``walknet.figures`` draws
Figure 4, and angry to calm, the other diagonal). Conditions that ask for the same thing share
one run: the neutral, straight, walking condition stands for its zone, its direction, its
signature and its function. Each condition is generated for ``seconds`` from each of ``seeds``
fixed seeds (the same seeds for every condition) and tracked by a MuJoCo humanoid. Recorded takes
(a folder of BVH, ``../shared/data`` by default) add reference rows: real mocap against the same
mocap tracked.

Every number comes from the project's single definitions: ``apps.cmd_physics.track_report`` (the
document of ``walknet track``) over :mod:`physics.metrics` on joint centres, floor y = 0, the
kinematic input as given and the simulation as it ran.

Mode. ``"auto"`` (the default) prefers an assist-free tracker if one keeps the figure up: every
assist-free mode (``"balance"`` first, then ``"pd"``) tracks the neutral walk and, when there is
one, the first recorded walk, for at least PROBE_S seconds, and the first mode with no fall there
is used; otherwise ``"assist"``. The choice and its evidence are in the report.

Reproducibility. Seeds are fixed, the generator draws counter-based random numbers and MuJoCo is
deterministic, and every worker runs torch and BLAS on one thread, so a run gives the same numbers
whatever the number of workers. Wall-clock quantities (real-time factors, solve times, dates)
live under keys named ``timing`` or in the top-level ``run`` section and are excluded from that
promise (:func:`comparable` drops them). The balance controller's QP time limit (a real-time
safeguard whose PD fallback would depend on the machine's load) is lifted: the study is offline.

Output: :mod:`apps.report_summary` pools the runs into rows, the table and the findings;
:func:`apps.report_page.write_report` writes ``report.json``, the PNG plots and ``report.html``.
"""
from __future__ import annotations

import hashlib
import logging
import math
import multiprocessing as mp
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timezone
from itertools import zip_longest
from pathlib import Path
from typing import Sequence

import numpy as np

from apps.report_summary import ASSIST_FREE, aggregate, choose_mode, summarise, summary_table
from walknet.descriptor import Descriptor, LabelTable
from walknet.evaluation import CALM, ZONES

log = logging.getLogger(__name__)

FORMAT = "walknet-report/1"
ROOT = Path(__file__).resolve().parents[1]
LEVEL_NAMES = {1.0: "L", 2.0: "N", 3.0: "H"}
DIRECTIONS = {"sharp left": -1.0, "gentle left": -0.5, "straight": 0.0, "gentle right": 0.5,
              "sharp right": 1.0}
TRANSITIONS = (("sad to happy", (1.0, 1.0), (3.0, 3.0)),
               ("angry to calm", (1.0, 3.0), (3.0, 1.0)))
PROBE_S = 10.0   # the shortest walk that decides --mode auto (a 2 s walk rarely falls)
# Keys holding wall-clock numbers (the table shows real-time factors), at any depth.
TIMING_KEYS = ("timing", "run", "table_markdown")


def default_takes_folder() -> Path:
    """``$WALKNET_DATA`` or ``../shared/data`` beside the repository."""
    return Path(os.environ.get("WALKNET_DATA", ROOT.parent / "shared" / "data"))


# --------------------------------------------------------------------------------------------
# Settings and the grid


@dataclass
class ReportConfig:
    """What the study runs.

    seconds:      length of each generated condition (20, Figure 5a's path length).
    seeds:        generator seeds per condition, ``seed`` .. ``seed + seeds - 1``.
    mode:         "auto" or a tracking mode of physics.tracking ("pd", "assist", "balance").
    take_seconds: recorded takes are clipped to this (None: ``seconds``).
    max_takes:    recorded takes used, spread over their contents (see :func:`select_takes`).
    jobs:         worker processes (None: the machine's cores).
    quick:        a tiny grid (one condition of each kind) for tests.
    """

    seconds: float = 20.0
    seeds: int = 3
    seed: int = 0
    mode: str = "auto"
    take_seconds: float | None = None
    max_takes: int = 16
    jobs: int | None = None
    quick: bool = False

    @classmethod
    def quick_settings(cls, **kw) -> "ReportConfig":
        return cls(**{"seconds": 2.0, "seeds": 1, "max_takes": 2, "quick": True, **kw})

    def validated(self) -> "ReportConfig":
        from physics.tracking import CONTROLLERS

        for name in ("seconds", "take_seconds"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)
                                      and v >= 0.2):
                raise ValueError(f"{name} must be at least 0.2 s, got {v!r}")
        for name, low in (("seeds", 1), ("max_takes", 0), ("jobs", 1)):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < low):
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        if self.mode != "auto" and self.mode not in CONTROLLERS:
            raise ValueError(f"unknown mode {self.mode!r}; use auto or one of "
                             f"{sorted(CONTROLLERS)}")
        return self


@dataclass(frozen=True)
class Condition:
    """One generated condition: ``before`` throughout, or until ``switch`` (a fraction of the
    walk) and ``after`` from then on. ``groups`` are the grid's questions it answers."""

    name: str
    groups: tuple[str, ...]
    before: Descriptor
    after: Descriptor | None = None
    switch: float = 0.5
    seen: bool = True

    def descriptor_at(self, frame: int, frames: int) -> Descriptor:
        if self.after is not None and frame >= int(round(self.switch * frames)):
            return self.after
        return self.before

    def to_dict(self) -> dict:
        d = {"name": self.name, "groups": list(self.groups), "seen": self.seen,
             "descriptor": self.before.to_dict()}
        if self.after is not None:
            d.update(descriptor_after=self.after.to_dict(), switch_fraction=self.switch)
        return d


def zone_name(valence: float, arousal: float) -> str:
    """"HV LA" style names of Figure 1's zones."""
    return f"{LEVEL_NAMES[valence]}V {LEVEL_NAMES[arousal]}A"


def study_grid(table: LabelTable, quick: bool = False) -> list[Condition]:
    """The conditions of the study (see the module docstring), the shared neutral walk first.

    quick: one condition of each kind (the neutral walk, the unseen zone, a sharp turn, a blend,
    a run and one transition).
    """
    base = Descriptor().validated(table)
    sigs = list(table.signatures)
    blend = {sigs[1], sigs[-1]} if len(sigs) > 2 else set(sigs)
    groups: dict[str, list[str]] = {"neutral walk": []}  # filled as others match it
    made: dict[str, Condition] = {"neutral walk": Condition("neutral walk", (), base)}

    def add(name, group, d, **kw):
        d = d.validated(table)
        for other in made.values():  # the same request runs once
            if other.after is None and not kw.get("after") and other.before == d:
                groups[other.name].append(group)
                return
        made[name] = Condition(name, (), d, **kw)
        groups[name] = [group]

    for v, a in ZONES:
        add(f"zone {zone_name(v, a)}" + (" (unseen)" if (v, a) == CALM else ""), "zone",
            Descriptor(valence=v, arousal=a), seen=(v, a) != CALM)
    for name, d in DIRECTIONS.items():
        add(f"turn {name}" if d else name, "direction", Descriptor(direction=d))
    for s in sigs:
        add(f"signature {s}", "signature", Descriptor(signature=s))
    add("blend " + " + ".join(sorted(blend)), "signature",
        Descriptor(signature={s: 1.0 for s in sorted(blend)}))
    for f in table.functions:
        add(f, "function", Descriptor(function=f))
    for name, (v0, a0), (v1, a1) in TRANSITIONS:
        add(f"transition {name}", "transition", Descriptor(valence=v0, arousal=a0),
            after=Descriptor(valence=v1, arousal=a1).validated(table))
    grid = [replace(c, groups=tuple(groups[n])) for n, c in made.items()]
    if quick:
        wanted = ["neutral walk", f"zone {zone_name(*CALM)} (unseen)", "turn sharp right",
                  next(c.name for c in grid if c.name.startswith("blend")),
                  next(c.name for c in grid if c.before.function.get("run")),
                  f"transition {TRANSITIONS[0][0]}"]
        grid = [c for c in grid if c.name in wanted]
    return grid


def select_takes(paths: Sequence[Path], folder: Path, max_takes: int, labels=None):
    """(chosen [(path, label or None)], skipped [(name, reason)]): recorded takes for the
    reference rows.

    Takes the labelling table labels (walking and running, as the corpus uses) are grouped by
    content and taken in turn from each group, evenly spaced within it (in path order), so a few
    takes span the styles and both datasets; a folder where no take is labelled is used
    unlabelled, as one group.
    """
    from walknet.labels import Labeling, Unlabelled

    labeling = Labeling.load(labels)
    labelled, skipped = {}, []
    for p in paths:
        try:
            lab = labeling.label(p.name)
        except Unlabelled as e:
            skipped.append((p.relative_to(folder).as_posix(), e.reason))
            continue
        labelled.setdefault(lab.content, []).append((p, lab))
    if not labelled:
        if paths:
            log.info("no take in %s is in the labelling table: using them unlabelled", folder)
        pool, order, skipped = {"": [(p, None) for p in paths]}, [""], []
    else:
        pool = labelled
        # Functions in turn, the plain content first within each (walk, run, walk-turn-left,
        # dash, ...), so that even two takes are a walk and a run.
        per_function: dict[str, list[str]] = {}
        for content in sorted(pool, key=lambda c: (len(c), c)):
            per_function.setdefault(pool[content][0][1].function, []).append(content)
        tiers = zip_longest(*(per_function[f] for f in sorted(per_function)))
        order = [c for tier in tiers for c in tier if c is not None]
    # Shares first (one more from each group in turn), then evenly spaced picks in a group.
    share = dict.fromkeys(order, 0)
    while sum(share.values()) < max_takes and any(share[k] < len(pool[k]) for k in share):
        for k in share:
            if share[k] < len(pool[k]) and sum(share.values()) < max_takes:
                share[k] += 1
    chosen = [item for k in share for item in _spread(pool[k], share[k])]
    chosen.sort(key=lambda pl: pl[0].relative_to(folder).as_posix())
    return chosen, skipped


def _spread(items: list, k: int) -> list:
    """``k`` items evenly spaced over ``items``, the first and (for k > 1) the last included."""
    if k >= len(items):
        return list(items)
    return [items[i] for i in np.round(np.linspace(0, len(items) - 1, k)).astype(int)]


# --------------------------------------------------------------------------------------------
# Jobs: one generated or recorded walk, tracked (runs in a worker process)


@dataclass
class Job:
    """Everything a worker needs; ``kind`` is "generated", "recorded" or "probe"."""

    index: int
    kind: str
    name: str
    mode: str
    seconds: float
    model: str                      # MJCF path or XML of the humanoid
    seed: int = 0
    checkpoint: str | None = None
    condition: Condition | None = None
    take: str | None = None
    label: dict | None = None


_CACHE: dict = {}


def _init_worker(level: int = logging.WARNING) -> None:
    """A spawned worker: logging at ``level`` and one thread (:func:`_one_thread`).

    The generator's runaway recoveries, the tracker's falls and the metrics' no-contact
    warnings are counted in the report instead of logged, except at DEBUG (``walknet -v``).
    """
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    _quiet(level)
    _one_thread()


COUNTED_LOGGERS = ("walknet.generator", "physics.metrics", "physics.tracking")


def _quiet(level: int) -> dict[str, int]:
    """Raise the counted loggers to ERROR unless ``level`` is DEBUG; their previous levels."""
    before = {n: logging.getLogger(n).level for n in COUNTED_LOGGERS}
    if level > logging.DEBUG:
        for n in COUNTED_LOGGERS:
            logging.getLogger(n).setLevel(logging.ERROR)
    return before


def _one_thread() -> None:
    """One thread for torch and BLAS: the cores are shared out as processes, and the same
    reduction order in every process keeps the numbers identical."""
    import torch

    from physics.balance import limit_blas_threads

    torch.set_num_threads(1)
    limit_blas_threads(1)


def _cached(key, make):
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def generate_condition(checkpoint, condition: Condition, seconds: float, seed: int):
    """The Motion of ``condition`` for ``seconds`` from a Generator seeded ``seed``; and its
    re-seed count."""
    from walknet.bvh import Motion
    from walknet.generator import Generator

    gen = Generator(checkpoint, rng=seed)
    frames = max(2, int(round(seconds * gen.fps)) + 1)
    poses = [gen.step(condition.descriptor_at(t, frames)) for t in range(frames)]
    return Motion.from_poses(poses, gen.fps, f"generated:{condition.name}:seed{seed}"), \
        gen.reseeds


def recorded_motion(path, seconds: float):
    """A recorded take at 30 fps, clipped to ``seconds``."""
    from walknet.bvh import read_bvh

    motion = read_bvh(path).resample(30.0)
    return motion.slice(0, min(motion.num_frames, int(round(seconds * 30.0)) + 1))


def foot_traces(positions: np.ndarray, skeleton, fps: float) -> dict:
    """Per foot (left, right): the lowest point's height (T,), the planar speed of that point
    from each frame to the next (T-1,), and whether the foot is in contact (T-1,), as
    physics.metrics defines contact (5 cm, both frames)."""
    from physics import metrics

    out = {}
    for side, pts in metrics.foot_points(skeleton).items():
        p = positions[:, pts]
        h = p[:, :, 1]
        low = h.argmin(axis=1)
        speed = metrics.planar_speeds(p, fps)
        out[side] = {"height": h[np.arange(len(h)), low],
                     "speed": speed[np.arange(len(speed)), low[:-1]],
                     "contact": metrics.contacts(h).any(axis=1)}
    return out


def run_job(job: Job) -> dict:
    """Generate or read the walk, track it, measure both: a JSON-able run document plus
    ``series`` (numpy arrays for the plots, not written to the JSON)."""
    from apps.cmd_physics import track_report
    from physics.mjcf import load_humanoid
    from physics.tracking import Tracker
    from walknet.features import root_trajectory

    t0 = time.perf_counter()
    reseeds = None
    if job.take is not None:
        motion = recorded_motion(job.take, job.seconds)
    else:
        from walknet.checkpoint import Checkpoint

        ck = _cached(("ck", job.checkpoint), lambda: Checkpoint.load(job.checkpoint))
        motion, reseeds = generate_condition(ck, job.condition, job.seconds, job.seed)
    t_gen = time.perf_counter() - t0
    humanoid = _cached(("model", job.model), lambda: load_humanoid(job.model))
    config = tracker_config(job.mode)
    t1 = time.perf_counter()
    tracker = Tracker(humanoid, motion, config)
    result = tracker.run()
    doc = track_report(result, tracker, source=job.take or f"generated:{job.name}",
                       model=job.model if not job.model.lstrip().startswith("<") else "built",
                       total_wall_s=time.perf_counter() - t0)
    timing = {"realtime_factor": doc.pop("realtime_factor"),
              "realtime_factor_total": doc.pop("realtime_factor_total"),
              "generate_s": t_gen, "track_s": time.perf_counter() - t1}
    stats = getattr(tracker.controller, "stats", None)
    if stats is not None:  # the balance controller's QP solves
        s = stats.to_dict()
        timing.update({k: s.pop(k) for k in ("mean_solve_ms", "max_solve_ms", "mean_qp_ms")})
        doc["solver"] = s
    doc.update(kind=job.kind, name=job.name, seed=job.seed, timing=timing)
    if reseeds is not None:
        doc["generator_reseeds"] = int(reseeds)
    if job.label is not None:
        doc["label"] = job.label
    fps = config.fps
    sk = result.kinematic.skeleton
    kin, sim = result.kinematic, result.physics
    doc["series"] = {
        "fps": fps,
        "kinematic": {"path": root_trajectory(kin),
                      "feet": foot_traces(kin.world_positions(), sk, fps)},
        "physics": {"path": root_trajectory(sim),
                    "feet": foot_traces(sim.world_positions(), sk, fps)},
        "fall_times": list(result.fall_times),
    }
    return doc


def tracker_config(mode: str):
    """The study's TrackerConfig: the defaults, and for the balance mode no QP time limit
    (its PD fallback on a slow solve is a real-time safeguard, and would make the numbers
    depend on the machine's load; the study runs offline)."""
    from physics.tracking import TrackerConfig

    config = TrackerConfig(mode=mode)
    if mode == "balance":
        from physics.balance import BalanceConfig

        config.balance = BalanceConfig(solve_timeout_s=math.inf)
    return config


def _run_indexed(job: Job):
    try:
        return job.index, run_job(job), None
    except Exception as e:  # reported by the parent with the job's name
        import traceback

        return job.index, None, f"{type(e).__name__}: {e}\n{traceback.format_exc()}"


class Workers:
    """Processes that run jobs (spawned once, reused for every batch; 1: this process), each
    on one thread. A context manager. A worker that dies (a crash in native code) fails the
    batch with RuntimeError rather than leaving it waiting."""

    def __init__(self, processes: int, progress: bool = True):
        self.processes = max(1, int(processes))
        self.progress = progress
        self._pool: ProcessPoolExecutor | None = None
        self._levels: dict[str, int] = {}

    def __enter__(self) -> "Workers":
        level = logging.getLogger().getEffectiveLevel()
        if self.processes > 1:
            self._pool = ProcessPoolExecutor(self.processes, mp.get_context("spawn"),
                                             initializer=_init_worker, initargs=(level,))
        else:
            self._levels = _quiet(level)
            _one_thread()
        return self

    def __exit__(self, kind, value, tb) -> None:
        for name, level in self._levels.items():
            logging.getLogger(name).setLevel(level)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=kind is not None)
            self._pool = None

    def run(self, jobs: Sequence[Job], desc: str = "report") -> list[dict]:
        """Results of ``jobs`` in job order, with a progress bar; a failed job raises
        RuntimeError naming it."""
        from tqdm import tqdm

        if self._pool is not None:
            futures = [self._pool.submit(_run_indexed, j) for j in jobs]
            stream = (f.result() for f in as_completed(futures))
        else:
            stream = map(_run_indexed, jobs)
        results: dict[int, dict] = {}
        errors = []
        try:
            for i, doc, err in tqdm(stream, total=len(jobs), desc=desc, unit="run",
                                    disable=not self.progress):
                if err is not None:
                    errors.append((i, err))
                else:
                    results[i] = doc
        except BrokenProcessPool as e:
            raise RuntimeError(f"a worker process died during {desc!r} ({e}); rerun with "
                               "--jobs 1 to see where") from e
        if errors:
            i, err = min(errors)
            job = next(j for j in jobs if j.index == i)
            raise RuntimeError(f"{job.kind} run {job.name!r} (seed {job.seed}) failed: "
                               f"{err.splitlines()[0]}\n{err}")
        return [results[j.index] for j in jobs]


# --------------------------------------------------------------------------------------------
# The study


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def versions() -> dict:
    """Python, the packages that shape the numbers, and the repository's commit."""
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("walknet", "numpy", "scipy", "torch", "mujoco", "casadi", "matplotlib"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    try:
        out["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, text=True,
                                           capture_output=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, text=True, capture_output=True, check=True).stdout
        out["git_dirty"] = bool(dirty.strip())
    except (OSError, subprocess.CalledProcessError):
        out["git_commit"] = None
    return out


def _generated_model(ck) -> str:
    """The shipped humanoid of the checkpoint's skeleton, else one built for it and shaped by a
    4 s neutral walk of a separate seed (as ``walknet track --generate`` does)."""
    from physics.mjcf import HumanoidConfig, build_humanoid, find_model
    from walknet.generator import Generator

    found = find_model(ck.skeleton)
    if found is not None:
        return str(found)
    log.info("no shipped model fits the checkpoint's skeleton: building one for it")
    shape = Generator(ck, rng=10_000).generate(None, int(4 * ck.spec.fps))
    return build_humanoid(ck.skeleton, HumanoidConfig(), shape)


def _take_model(path: Path, seconds: float, by_body: dict) -> str:
    """The humanoid for a recorded take: the shipped one of its body, else one built for it
    (shaped by the take itself), once per skeleton fingerprint in ``by_body``."""
    from physics.mjcf import HumanoidConfig, build_humanoid, find_model

    motion = recorded_motion(path, seconds)
    key = motion.skeleton.fingerprint()
    if key not in by_body:
        found = find_model(motion.skeleton)
        if found is None:
            log.info("no shipped model fits %s: building one for it", path.name)
        by_body[key] = (str(found) if found is not None
                        else build_humanoid(motion.skeleton, HumanoidConfig(), motion))
    return by_body[key]


def run_study(checkpoint_path, config: ReportConfig, takes_folder: Path | None,
              progress: bool = True) -> tuple[dict, list[dict]]:
    """Run the grid and the recorded takes; (the report document, every run with its series).

    takes_folder: a folder of BVH takes (recursive) or None for no reference rows.
    """
    from walknet.checkpoint import Checkpoint
    from walknet.corpus import find_takes

    config = config.validated()
    t_start = time.perf_counter()
    checkpoint_path = Path(checkpoint_path)
    ck = Checkpoint.load(checkpoint_path)
    grid = study_grid(ck.table, config.quick)
    gen_model = _generated_model(ck)
    take_s = config.take_seconds or config.seconds
    jobs_n = config.jobs or os.cpu_count() or 1

    chosen, skipped = [], []
    take_models: dict[str, str] = {}
    if takes_folder is not None and config.max_takes:
        paths = find_takes(takes_folder)
        if not paths:
            raise ValueError(f"no .bvh or .bvh.gz takes under {takes_folder}")
        chosen, skipped = select_takes(paths, takes_folder, config.max_takes)
        usable, by_body = [], {}
        for p, lab in chosen:
            try:
                take_models[str(p)] = _take_model(p, take_s, by_body)
                usable.append((p, lab))
            except ValueError as e:  # BVHError, ModelBuildError: a bad take, not a bad study
                log.warning("recorded take %s left out: %s", p.name, e)
                skipped.append((p.relative_to(takes_folder).as_posix(), str(e)))
        chosen = usable

    # The probes run first: the grid's mode may depend on them.
    probe_jobs = _probe_jobs(grid[0], chosen, config, take_s, gen_model, take_models,
                             str(checkpoint_path)) if config.mode == "auto" else []
    with Workers(jobs_n, progress) as workers:
        probes = workers.run(probe_jobs, desc="checking assist-free modes") if probe_jobs else []
        mode = choose_mode(config.mode, [_public(p) for p in probes])
        log.debug("%s", mode["statement"])
        runs = workers.run(_grid_jobs(grid, chosen, mode["used"], config, take_s, gen_model,
                                      take_models, str(checkpoint_path)),
                           desc=f"report ({mode['used']})")

    rows, conditions = [], []
    for c in grid:
        mine = [r for r in runs if r["kind"] == "generated" and r["name"] == c.name]
        rows.append(aggregate(c.name, "generated", mine, {"groups": list(c.groups),
                                                          "seen": c.seen}))
        conditions.append({**c.to_dict(), "runs": [_public(r) for r in mine]})
    recorded = [r for r in runs if r["kind"] == "recorded"]
    by_function: dict[str, list[dict]] = {}
    for r in recorded:
        by_function.setdefault((r.get("label") or {}).get("function", ""), []).append(r)
    for f, rs in sorted(by_function.items()):
        rows.append(aggregate(f"recorded {f}".strip(), "recorded", rs,
                              {"takes": [Path(r["source"]).name for r in rs]}))
    lines = summarise(rows, mode)
    doc = {
        "format": FORMAT,
        "about": "Foot sliding and tracking of WalkNet's kinematic output against its physics-"
                 "tracked output (walknet report). Metrics: physics.metrics on joint centres, "
                 "floor y = 0, via apps.cmd_physics.track_report.",
        "summary": {"lines": lines, "table_markdown": summary_table(rows)},
        "settings": {**asdict(config), "take_seconds": take_s, "jobs": None,
                     "seeds_used": [config.seed + s for s in range(config.seeds)],
                     "checkpoint": {"path": str(checkpoint_path),
                                    "sha256": _sha256(checkpoint_path),
                                    "skeleton_fingerprint": ck.skeleton_fingerprint},
                     "generated_model": gen_model if not gen_model.lstrip().startswith("<")
                     else "built for the checkpoint's skeleton",
                     "takes_folder": str(takes_folder) if takes_folder is not None else None,
                     "tracker": _tracker_settings(mode["used"])},
        "versions": versions(),
        "mode": mode,
        "rows": rows,
        "conditions": conditions,
        "recorded": {"takes": [_public(r) for r in recorded],
                     "skipped": [{"take": n, "reason": why} for n, why in skipped]},
        "reproducibility": {
            "deterministic": "every number outside the keys named here, for the same "
                             "settings, checkpoint, takes and versions, whatever --jobs",
            "excluded_keys": list(TIMING_KEYS),
            "why": "wall-clock times and real-time factors depend on the machine and its load",
            "balance_note": "balance mode runs without its QP time limit (the PD fallback on "
                            "a slow solve would depend on the machine's load)",
        },
        "run": {"created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "jobs": jobs_n, "cpu_count": os.cpu_count(),
                "wall_s": time.perf_counter() - t_start, "command": sys.argv},
    }
    return doc, runs + list(probes)


def _probe_jobs(base, chosen, config, take_s, gen_model, take_models, checkpoint):
    """The neutral walk and the first recorded walk, in every assist-free mode there is."""
    from physics.tracking import CONTROLLERS

    jobs = []
    take = next(((p, lab) for p, lab in chosen if lab is not None and lab.function == "walk"),
                chosen[0] if chosen else None)
    for m in (m for m in ASSIST_FREE if m in CONTROLLERS):
        jobs.append(Job(len(jobs), "probe", base.name, m, max(config.seconds, PROBE_S),
                        gen_model, seed=config.seed, checkpoint=checkpoint, condition=base))
        if take is not None:
            jobs.append(Job(len(jobs), "probe", take[0].name, m, max(take_s, PROBE_S),
                            take_models[str(take[0])], take=str(take[0])))
    return jobs


def _grid_jobs(grid, chosen, mode, config, take_s, gen_model, take_models, checkpoint):
    jobs = []
    for c in grid:
        for s in range(config.seeds):
            jobs.append(Job(len(jobs), "generated", c.name, mode, config.seconds, gen_model,
                            seed=config.seed + s, checkpoint=checkpoint, condition=c))
    for p, lab in chosen:
        jobs.append(Job(len(jobs), "recorded", p.name, mode, take_s, take_models[str(p)],
                        take=str(p), label=asdict(lab) if lab is not None else None))
    return jobs


def _tracker_settings(mode: str) -> dict:
    config = tracker_config(mode)
    out = asdict(config)
    if config.balance is not None:
        out["balance"] = {k: (None if isinstance(v, float) and math.isinf(v) else v)
                          for k, v in asdict(config.balance).items()}
    return out


def _public(run: dict) -> dict:
    return {k: v for k, v in run.items() if k != "series"}


def comparable(doc):
    """``doc`` without its wall-clock parts (keys in TIMING_KEYS, at any depth)."""
    if isinstance(doc, dict):
        return {k: comparable(v) for k, v in doc.items() if k not in TIMING_KEYS}
    if isinstance(doc, list):
        return [comparable(v) for v in doc]
    return doc
