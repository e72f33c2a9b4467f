"""``walknet build-models`` and ``walknet track``: the MuJoCo humanoids, and walks tracked by them.

``build-models`` regenerates ``models_xml/bandai.xml`` and ``models_xml/moda.xml`` from the
corpus: the skeleton of each, its mean walking pose (Bandai's ``walk_normal`` takes; the MoDa
take) and hinge ranges from every take (Bandai's walking and running takes) with a margin.

``track`` runs a humanoid headless along a BVH take or a live generator and writes the foot
contact metrics of the kinematic input and of the simulated output side by side as JSON.
"""
from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from pathlib import Path

from apps.cmd_model import add_sampling_options

log = logging.getLogger("walknet.cli")

DEFAULT_DATA = Path("../shared/data")

# What each shipped model is built from (folder under --data, file pattern, reading scale, body).
# MoDa's file says centimetres, but its numbers are inches: at 0.01 m per unit the actor would
# stand 0.62 m tall, at 0.0254 she stands 1.56 m (the builder refuses the former).
MODEL_SOURCES = {
    "bandai": {"folder": "bandai", "reference": "*walk_normal*", "scale": 0.01,
               "body_mass": 73.0, "sex": "male"},
    "moda": {"folder": "moda", "reference": "*.bvh", "scale": 0.0254,
             "body_mass": 61.9, "sex": "female"},
}


def register(subparsers) -> None:
    b = subparsers.add_parser(
        "build-models", help="regenerate the MuJoCo humanoids in models_xml/ from the corpus",
        description="Build models_xml/bandai.xml and models_xml/moda.xml: skeleton, mean walking "
                    "pose and hinge ranges (with a margin) from the takes under --data.")
    b.add_argument("--data", type=Path, default=DEFAULT_DATA,
                   help="corpus folder with bandai/ and moda/ (default ../shared/data)")
    b.add_argument("--out", type=Path, default=None, help="output folder (default models_xml/)")
    b.add_argument("--only", choices=sorted(MODEL_SOURCES), action="append", default=None,
                   help="build only this model (repeatable)")
    b.add_argument("--margin", type=float, default=None,
                   help="degrees added to each side of the corpus hinge ranges (default 15)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.set_defaults(func=run_build_models)

    t = subparsers.add_parser(
        "track", help="track a BVH take (or a live generator) with the physical humanoid",
        description="Simulate the MuJoCo humanoid following MOTION (or a live walk with "
                    "--generate), headless, and write kinematic and physics metrics side by side.")
    t.add_argument("motion", type=Path, nargs="?", default=None, help=".bvh or .bvh.gz take")
    t.add_argument("--json", type=Path, default=None, help="write the metrics here (JSON)")
    t.add_argument("--out", type=Path, default=None, help="write the simulated motion as BVH")
    t.add_argument("--assist", action="store_true",
                   help="add the residual root wrench (assist mode; default: PD only)")
    t.add_argument("--balance", action="store_true",
                   help="QP balance controller: joint torques only, no assist (physics/balance.py)")
    t.add_argument("--seconds", type=float, default=None,
                   help="track only this long (required with --generate)")
    t.add_argument("--model", type=Path, default=None,
                   help="MJCF humanoid (default: the shipped model of the take's skeleton, else "
                        "one built for it)")
    t.add_argument("--scale", type=float, default=None,
                   help="metres per file unit when reading MOTION (default: guessed from the "
                        "figure's height, e.g. 0.01 for Bandai, 0.0254 for MoDa)")
    t.add_argument("--no-feedforward", action="store_true",
                   help="no inverse-dynamics feedforward torques")
    t.add_argument("--gain-scale", type=float, default=1.0, help="multiply servo stiffness")
    t.add_argument("--swing-clearance", type=float, default=None, metavar="METRES",
                   help="pd and assist modes: the least clearance a fast swing foot of the target "
                        "keeps under its lowest point (default: TrackerConfig's, 0.032; 0: track "
                        "the reference's feet as they are)")
    t.add_argument("--no-plant-feet", action="store_true",
                   help="with --balance: follow the reference's planted feet as they are, not "
                        "put flat on the floor (RepairConfig.plant_feet)")
    t.add_argument("--no-com-shift", action="store_true",
                   help="with --balance: keep the reference's centre of mass as it is, not "
                        "moved so its centre of pressure lies under the feet "
                        "(RepairConfig.com_shift)")
    t.add_argument("--pose-smoothing", type=float, default=None, metavar="SECONDS",
                   help="with --balance on a motion file: smooth the reference's pose over time "
                        "by a Gaussian of this standard deviation first (0.067 measured best on "
                        "generated walks, worse for recorded walks under pushes; default: 0, "
                        "off; RepairConfig.pose_smoothing_s)")
    t.add_argument("--no-anchor", action="store_true",
                   help="with --balance: follow the reference's path as given, not moved so its "
                        "standing foot neither slides nor hovers (TrackerConfig.anchor_stance)")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = t.add_argument_group("live generator (--generate, same descriptor flags as generate)")
    g.add_argument("--generate", action="store_true", help="track a live walknet Generator")
    g.add_argument("--checkpoint", type=Path, default=None,
                   help="checkpoint (default: the shipped walknet/data/default.safetensors)")
    g.add_argument("--valence", type=float, default=2.0, help="0..4 (1 low, 2 neutral, 3 high)")
    g.add_argument("--arousal", type=float, default=2.0, help="0..4 (1 low, 2 neutral, 3 high)")
    g.add_argument("--direction", type=float, default=0.0,
                   help="-1..1, positive turns to the subject's right")
    g.add_argument("--signature", default="neutral", help="signature weights NAME:W,...")
    g.add_argument("--function", default="walk", help="function weights NAME:W,... (walk, run)")
    g.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    g.add_argument("--lookahead", type=int, default=2, metavar="FRAMES",
                   help="with --balance: frames the generator runs ahead of the figure so the "
                        "controller sees them coming (BalanceConfig.stream_lookahead; default 2, "
                        "0: none)")
    g.add_argument("--whole", action="store_true",
                   help="generate the whole walk first and track it as a take: the balance "
                        "mode's whole-take repairs (planting, centre-of-mass re-planning) then "
                        "apply, which a live stream cannot have (the 26 generated walks of "
                        "benchmarks/bench_balance.py --generated: 122 falls against 177 fed "
                        "live)")
    g.add_argument("--clamp", action="store_true",
                   help="clamp out-of-range descriptor values instead of refusing them")
    add_sampling_options(g)
    t.set_defaults(func=run_track)


# --- build-models -----------------------------------------------------------------------------


def _takes(folder: Path, pattern: str = "*") -> list[Path]:
    return sorted(p for p in folder.rglob(pattern)
                  if p.name.endswith(".bvh") or p.name.endswith(".bvh.gz"))


def run_build_models(args) -> int:
    from tqdm import tqdm

    from apps.cli import UserError
    from physics.mjcf import MODELS_DIR, HumanoidConfig, build_humanoid, joint_ranges, plan_humanoid
    from walknet.bvh import read_bvh

    out = args.out or MODELS_DIR
    names = args.only or sorted(MODEL_SOURCES)
    if not args.data.is_dir():
        raise UserError(f"no corpus folder at {args.data} (pass --data)")
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        src = MODEL_SOURCES[name]
        folder = args.data / src["folder"]
        files = _takes(folder)
        refs = _takes(folder, src["reference"])
        if not files or not refs:
            raise UserError(f"{name}: no takes under {folder}")
        t0 = time.perf_counter()
        motions = [read_bvh(p, scale=src["scale"])
                   for p in tqdm(files, desc=f"reading {name}", unit="take", leave=False,
                                 disable=args.no_progress or not sys.stderr.isatty())]
        by_path = dict(zip(files, motions))
        skeleton = motions[0].skeleton
        reference = _concat([by_path[p].resample(30.0) for p in refs])
        config = HumanoidConfig(body_mass=src["body_mass"], sex=src["sex"])
        if args.margin is not None:
            config.range_margin_deg = args.margin
        layout, _ = plan_humanoid(skeleton, config, reference)
        usable = [m for m in motions if m.skeleton.names == skeleton.names]
        ranges = joint_ranges(usable, layout, config.range_margin_deg)
        xml = build_humanoid(skeleton, config, reference, ranges)
        header = (f"<!-- Generated by `walknet build-models --data {args.data}`: do not edit.\n"
                  f"     {name}: skeleton of {files[0].name} (read at {src['scale']} m per unit), "
                  f"mean pose of {len(refs)} take(s) matching {src['reference']!r}, hinge ranges "
                  f"from {len(usable)} take(s) + {config.range_margin_deg:g} deg, "
                  f"{config.body_mass:g} kg ({config.sex}, de Leva 1996). -->\n")
        path = out / f"{name}.xml"
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(header + xml)
        os.replace(tmp, path)
        print(f"wrote {path}: {len(layout.bodies)} bodies, {layout.total_mass:.1f} kg, "
              f"standing height {layout.standing_height:.3f} m, {len(usable)} takes "
              f"({time.perf_counter() - t0:.1f} s)")
    return 0


def _concat(motions):
    """One Motion of several takes of one skeleton (for the mean pose; no continuity needed)."""
    import numpy as np

    from walknet.bvh import Motion

    first = motions[0]
    return Motion(first.skeleton, np.concatenate([m.rotations for m in motions]),
                  np.concatenate([m.translations for m in motions]), first.fps, "reference takes")


# --- track ------------------------------------------------------------------------------------


def run_track(args) -> int:
    from dataclasses import asdict

    from apps.cli import UserError
    from physics.balance import MAX_STREAM_LOOKAHEAD, BalanceConfig
    from physics.repair import RepairConfig
    from physics.tracking import Tracker, TrackerConfig

    if args.seconds is not None and not args.seconds > 0:
        raise UserError(f"--seconds must be positive, got {args.seconds}")
    if args.generate == (args.motion is not None):
        raise UserError("give either MOTION or --generate")
    if args.generate and args.seconds is None:
        raise UserError("--generate needs --seconds")
    if args.whole and not args.generate:
        raise UserError("--whole is how a generated walk is tracked: give --generate")
    if args.json is None and args.out is None:
        raise UserError("nothing to write: give --json and/or --out")
    if args.assist and args.balance:
        raise UserError("give --assist or --balance, not both")
    for flag in ("no_plant_feet", "no_com_shift", "no_anchor"):
        if getattr(args, flag) and not args.balance:
            raise UserError(f"--{flag.replace('_', '-')} is a balance-mode repair: give "
                            "--balance")
    if args.pose_smoothing is not None:
        if not args.balance:
            raise UserError("--pose-smoothing is a balance-mode repair: give --balance")
        if not (math.isfinite(args.pose_smoothing) and args.pose_smoothing >= 0):
            raise UserError(f"--pose-smoothing must be 0 or more seconds, got "
                            f"{args.pose_smoothing}")
    if not 0 <= args.lookahead <= MAX_STREAM_LOOKAHEAD:
        raise UserError(f"--lookahead must be 0 to {MAX_STREAM_LOOKAHEAD} frames, got "
                        f"{args.lookahead}")
    config = TrackerConfig(mode="balance" if args.balance else "assist" if args.assist else "pd",
                           feedforward=not args.no_feedforward, gain_scale=args.gain_scale,
                           swing_clearance=TrackerConfig.swing_clearance
                           if args.swing_clearance is None else args.swing_clearance,
                           repair=RepairConfig(plant_feet=not args.no_plant_feet,
                                               com_shift=not args.no_com_shift,
                                               pose_smoothing_s=RepairConfig.pose_smoothing_s
                                               if args.pose_smoothing is None
                                               else args.pose_smoothing),
                           anchor_stance=False if args.no_anchor else None)
    if args.balance and args.generate and not args.whole:
        # A generator can run ahead of the figure (it steps when the tracker asks).
        config.balance = BalanceConfig(stream_lookahead=args.lookahead)
    source, reference, skeleton, shape, generator = _reference(args)
    model = _model(args, skeleton, shape)
    t0 = time.perf_counter()
    tracker = Tracker(model, reference, config)
    frames = None if args.seconds is None else max(1, int(round(args.seconds * config.fps)))
    result = tracker.run(frames, progress=not args.no_progress and sys.stderr.isatty())
    total_wall = time.perf_counter() - t0
    if result.physics.num_frames < 2:
        raise UserError("the reference is too short to track (fewer than 2 frames)")
    doc = track_report(result, tracker, source=source, model=str(args.model or model_name(model)),
                       total_wall_s=total_wall)
    if args.balance:
        doc["balance_solver"] = tracker.controller.stats.to_dict()
        applied = tracker.controller.applied_repair
        doc["repair"] = None if applied is None else asdict(applied)
    if args.generate:
        doc["generator"] = generator.config.to_dict()
        doc["generated"] = "whole walk" if args.whole else "live stream"
        if args.balance and not args.whole:
            doc["stream_lookahead"] = args.lookahead
    if args.json is not None:
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, args.json)
    if args.out is not None:
        from walknet.bvh import write_bvh

        write_bvh(args.out, result.physics)
    p, k = doc["physics"], doc["kinematic"]
    cp = (doc.get("balance_solver") or {}).get("capture_error_cm")
    margin = (f", capture point {cp['median']:.1f} cm off the reference's (median; 95th "
              f"percentile {cp['p95']:.1f})" if cp else "")
    print(f"tracked {doc['duration_s']:.1f} s ({doc['mode']}): {p['falls']} falls, MPJPE "
          f"{p['mpjpe_cm']:.2f} cm, foot slide {_num(k['foot_slide_cm_s'])} -> "
          f"{_num(p['foot_slide_cm_s'])} cm/s, assist share {p['assist_share']:.3f}"
          f"{margin}, {doc['realtime_factor']:.1f}x real time")
    return 0


def _support(tracker) -> dict | None:
    check = getattr(tracker.controller, "support_check", lambda: None)()
    return None if check is None else check.to_dict()


def _num(v) -> str:
    return "n/a" if v is None else f"{v:.1f}"


def model_name(model) -> str:
    return model if isinstance(model, str) and not model.lstrip().startswith("<") else "built"


def _reference(args):
    """(source label, reference stream or Motion, skeleton, Motion to shape a new model, the
    Generator or None)."""
    from apps.cli import UserError
    from walknet.bvh import read_bvh

    if not args.generate:
        if not args.motion.exists():
            raise FileNotFoundError(f"no such file: {args.motion}")
        motion = (read_bvh(args.motion) if args.scale is None
                  else read_bvh(args.motion, scale=args.scale))
        if motion.num_frames < 2:
            raise UserError(f"{args.motion} has {motion.num_frames} frame; tracking needs 2 "
                            "or more")
        return str(args.motion), motion, motion.skeleton, motion, None

    from apps.cmd_model import generator_config, requested_descriptor
    from physics.tracking import GeneratorReference
    from walknet.checkpoint import Checkpoint, default_checkpoint_path
    from walknet.generator import Generator

    path = args.checkpoint or default_checkpoint_path()
    if not Path(path).exists():
        raise UserError(f"no checkpoint at {path} (train one, or pass --checkpoint)")
    ck = Checkpoint.load(path)
    used = requested_descriptor(args, ck.table)
    gen = Generator(ck, rng=args.seed, config=generator_config(args))
    if args.whole:
        # One frame more than the tracked length: the last frame's velocity needs the next.
        walk = gen.generate(used, int(round(args.seconds * gen.fps)) + 1)
        return f"generator:{path}", walk, gen.skeleton, walk, gen
    # No shape yet: if no shipped model fits, _model walks a separate agent to shape one.
    return f"generator:{path}", GeneratorReference(gen, used), gen.skeleton, None, gen


def _model(args, skeleton, shape):
    """The MJCF path to use (or XML built for the skeleton)."""
    from physics.mjcf import HumanoidConfig, build_humanoid, find_model

    if args.model is not None:
        if not args.model.exists():
            raise FileNotFoundError(f"no MJCF file at {args.model}")
        return str(args.model)
    found = find_model(skeleton)
    if found is not None:
        log.info("using the shipped model %s", found)
        return str(found)
    if shape is None and args.generate:
        from walknet.checkpoint import Checkpoint, default_checkpoint_path
        from walknet.generator import Generator

        gen = Generator(Checkpoint.load(args.checkpoint or default_checkpoint_path()),
                        rng=args.seed + 1)
        shape = gen.generate(None, int(4 * gen.fps))
    log.info("no shipped model fits this skeleton: building one for it")
    return build_humanoid(skeleton, HumanoidConfig(), shape)


def track_report(result, tracker, source: str = "", model: str = "",
                 total_wall_s: float | None = None) -> dict:
    """The JSON document of ``walknet track``: settings, then kinematic and physics metrics.

    Both metric sets are physics.metrics.motion_metrics on joint centres, floor y = 0: the
    kinematic input as given, the simulation as it ran. ``mpjpe_cm`` compares the simulation
    with the reference as tracked (lifted by ``height_offset_cm``; where ``anchored``, moved by
    the stance anchoring, ``path_repair`` saying how far, see physics.metrics.path_repair; in
    balance mode moved with the walker's standing feet, ``path_follow``);
    ``mpjpe_unfollowed_cm`` compares with the reference before that last move, and
    ``mpjpe_root_relative_cm`` each frame's joints about its own root in both (the pose's error
    without the path's). ``reference_support`` (balance mode on a whole take, else null) says
    what the repaired reference asks of its feet: the share of its planted frames on a sole's
    edge or corner and how far its centre of pressure lies outside the soles
    (physics.reference.MotionReference.support_check).
    """
    import numpy as np

    from physics import metrics

    sk = result.kinematic.skeleton
    fps = tracker.config.fps
    kin_pos = result.kinematic.world_positions()
    sim_pos = result.physics.world_positions()
    kin = metrics.motion_metrics(kin_pos, sk, fps).to_dict()
    phys = metrics.motion_metrics(sim_pos, sk, fps).to_dict()
    duration = result.duration_s
    mass = tracker.humanoid.total_mass
    forces = result.assist_force if len(result.assist_force) else [0.0]
    placed_pos = result.placed.world_positions()
    phys.update({
        "mpjpe_cm": metrics.mpjpe_cm(sim_pos, placed_pos),
        # Against the reference where it was before the controller moved it to the walker:
        # global error, the walker's path error included.
        "mpjpe_unfollowed_cm": metrics.mpjpe_cm(sim_pos, placed_pos - result.follow[:, None]),
        "mpjpe_root_relative_cm": metrics.root_relative_mpjpe_cm(sim_pos, placed_pos,
                                                                 sk.root_index()),
        "falls": result.falls,
        "fall_times_s": [float(t) for t in result.fall_times],
        "fall_reasons": list(result.fall_reasons),
        "falls_per_minute": metrics.falls_per_minute(result.fall_times, duration),
        "survival_s": metrics.survival_time(result.fall_times, duration),
        "assist_share": metrics.assist_share(forces, mass),
        "assist_force_n": float(np.mean(forces)),
        "assist_torque_nm": float(np.mean(result.assist_torque)) if len(result.assist_torque)
        else 0.0,
    })
    return {
        "mode": result.mode,
        "source": source,
        "model": model,
        "frames": result.physics.num_frames,
        "fps": fps,
        "duration_s": duration,
        "substeps": result.substeps,
        "timestep_s": result.timestep,
        "feedforward": result.feedforward,
        "swing_clearance_m": tracker.config.swing_clearance if tracker._clearance else 0.0,
        "swing_lifted_fraction": float(np.mean(result.swing_lift > 0))
        if len(result.swing_lift) else 0.0,
        "swing_lift_max_cm": 100.0 * float(result.swing_lift.max(initial=0.0)),
        "realtime_factor": result.realtime_factor,
        "realtime_factor_total": (duration / total_wall_s) if total_wall_s else None,
        "height_offset_cm": 100.0 * result.height_offset,
        "anchored": tracker.anchored,
        "path_repair": metrics.path_repair(result.anchor, fps),
        "path_follow": metrics.path_repair(result.follow, fps),
        "reference_support": _support(tracker),
        "body_mass_kg": mass,
        "kinematic": kin,
        "physics": phys,
    }
