"""``walknet eval`` and ``walknet figures``: what a checkpoint shows, against recorded data."""
from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path

from apps.cmd_model import add_sampling_options, generator_config

log = logging.getLogger("walknet.cli")


def _default_data() -> Path:
    root = Path(__file__).resolve().parents[1]
    return Path(os.environ.get("WALKNET_DATA", root.parent / "shared" / "data")) / "bandai"


def _common(p) -> None:
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="checkpoint (default: the shipped walknet/data/default.safetensors)")
    p.add_argument("--data", type=Path, default=None,
                   help="folder of recorded takes the checkpoint was trained on (default: "
                        "$WALKNET_DATA/bandai or ../shared/data/bandai)")
    p.add_argument("--labels", type=Path, default=None,
                   help="labelling table JSON (default: the shipped walknet/data/labels.json)")
    add_sampling_options(p)
    p.add_argument("--seconds", type=float, default=None,
                   help="length of each generated walk (default 20)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def register(subparsers) -> None:
    from walknet.evaluation import EvalConfig, StabilityConfig

    e = subparsers.add_parser(
        "eval", help="measure direction, affect, signature, recognisability and stability",
        description="Generate walks from a checkpoint and compare their gait features with the "
                    "recorded corpus; print every figure with PASS or MISS against its aim.")
    _common(e)
    e.add_argument("--seeds", type=int, default=EvalConfig.seeds,
                   help=f"walks per descriptor (default {EvalConfig.seeds})")
    e.add_argument("--minutes", type=float, default=StabilityConfig.minutes,
                   help=f"stability rollout per corner of the descriptor space (default "
                        f"{StabilityConfig.minutes:g}; 0 skips it)")
    e.add_argument("--json", type=Path, default=None, help="also write the report as JSON")
    e.set_defaults(func=run_eval)

    f = subparsers.add_parser(
        "figures", help="draw the paper's Figure 4 (affect transition) and 5a (paths) as PNG",
        description="Draw an affect transition (the paper's Figure 4) and ground paths for "
                    "several directions (Figure 5a) from a checkpoint, as PNG files in --out.")
    _common(f)
    f.add_argument("--out", type=Path, required=True, help="folder for the PNG files")
    f.add_argument("--no-data", action="store_true",
                   help="draw without the recorded corpus (no data reference lines)")
    f.set_defaults(func=run_figures)


def _setup(args):
    import torch

    from apps.cli import UserError
    from walknet.checkpoint import Checkpoint, default_checkpoint_path

    torch.set_num_threads(1)
    path = args.checkpoint or default_checkpoint_path()
    if not path.exists():
        raise UserError(f"no checkpoint at {path}" + (
            "" if args.checkpoint else " (the shipped one is missing; pass --checkpoint)"))
    if args.seconds is not None and not args.seconds > 0:
        raise UserError(f"--seconds must be positive, got {args.seconds}")
    gcfg = generator_config(args)
    return path, Checkpoint.load(path), gcfg


def _corpus(args, checkpoint):
    from apps.cli import UserError
    from walknet.corpus import Corpus

    folder = args.data or _default_data()
    if not folder.is_dir():
        raise UserError(f"no recorded data at {folder}: pass --data DIR (the folder the "
                        "checkpoint was trained on)")
    progress = not args.no_progress and sys.stderr.isatty()
    return Corpus.from_folder(folder, labels=args.labels, progress=progress,
                              skeleton=checkpoint.skeleton.fingerprint())


def run_eval(args) -> int:
    from dataclasses import replace

    from apps.cli import UserError
    from walknet.evaluation import EvalConfig, StabilityConfig, evaluate

    path, ck, gcfg = _setup(args)
    if args.seeds < 1:
        raise UserError(f"--seeds must be at least 1, got {args.seeds}")
    if args.minutes < 0:
        raise UserError(f"--minutes must be >= 0, got {args.minutes}")
    config = EvalConfig(seeds=args.seeds)
    if args.seconds is not None:
        config = replace(config, seconds=args.seconds)
    stability = StabilityConfig(minutes=args.minutes) if args.minutes > 0 else None
    corpus = _corpus(args, ck)
    progress = not args.no_progress and sys.stderr.isatty()
    report = evaluate(ck, corpus, config, stability, gcfg, progress=progress)
    report.meta["checkpoint"] = str(path)
    print(report.format())
    if args.json is not None:
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps(report.to_dict(), indent=1))
        os.replace(tmp, args.json)
        print(f"wrote {args.json}")
    return 0


def run_figures(args) -> int:
    from walknet.evaluation import recorded_gait
    from walknet.figures import draw_figures

    path, ck, gcfg = _setup(args)
    recorded = None if args.no_data else recorded_gait(_corpus(args, ck), 4.0)
    paths = draw_figures(ck, args.out, recorded, seconds=args.seconds or 20.0,
                         generator_config=gcfg)
    for p in paths:
        print(f"wrote {p}")
    return 0
