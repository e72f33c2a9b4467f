"""``walknet train`` and ``walknet generate``: an FCRBM from a folder of takes, walks from one."""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

log = logging.getLogger("walknet.cli")

_TRAIN_FLAGS = {  # option -> TrainConfig field, for the options a resumed run must not change
    "batch_size": "batch_size", "lr": "learning_rate", "final_lr": "final_learning_rate",
    "momentum": "momentum", "weight_decay": "weight_decay", "cd_k": "cd_k",
    "past_noise": "past_noise", "affect_jitter": "affect_jitter",
    "balance_affect": "balance_affect", "rollout_steps": "rollout_steps",
    "rollout_fraction": "rollout_fraction", "free_weight": "free_weight",
    "free_chains": "free_chains", "free_steps": "free_steps", "free_life": "free_life",
    "free_margin": "free_margin", "free_as_generated": "free_as_generated",
    "seed": "seed", "threads": "threads",
}


# TrainConfig's defaults, spelled out so that building the parser does not import torch (a test
# checks they agree with the dataclass).
TRAIN_DEFAULTS = {"epochs": 3000, "batch_size": 100, "learning_rate": 1e-3, "momentum": 0.9,
                  "weight_decay": 2e-4, "cd_k": 1, "past_noise": 0.0, "affect_jitter": 0.0,
                  "balance_affect": 0.0, "rollout_steps": 0, "rollout_fraction": 0.5,
                  "free_weight": 0.0, "free_chains": 32, "free_steps": 6, "free_life": 300,
                  "free_margin": 0.0, "free_as_generated": False,
                  "seed": 0, "threads": 1}


def register(subparsers) -> None:
    from types import SimpleNamespace

    d = SimpleNamespace(**TRAIN_DEFAULTS)
    p = subparsers.add_parser(
        "train", help="train the FCRBM on a folder of BVH takes",
        description="Train the FCRBM by contrastive divergence on every walking and running take "
                    "below DATA. Ctrl-C saves a resumable state to --out; --resume continues it.")
    p.add_argument("data", type=Path, help="folder of .bvh / .bvh.gz takes (searched recursively)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (.safetensors)")
    p.add_argument("--resume", action="store_true",
                   help="continue the training saved in --out (same data; --epochs may extend it)")
    p.add_argument("--epochs", type=int, default=None, help=f"epochs in all (default {d.epochs})")
    p.add_argument("--batch-size", type=int, default=None, help=f"default {d.batch_size}")
    p.add_argument("--lr", type=float, default=None,
                   help=f"learning rate (default {d.learning_rate:g})")
    p.add_argument("--final-lr", type=float, default=None,
                   help="decay the learning rate to this with a half cosine (default: constant)")
    p.add_argument("--momentum", type=float, default=None, help=f"default {d.momentum:g}")
    p.add_argument("--weight-decay", type=float, default=None, help=f"default {d.weight_decay:g}")
    p.add_argument("--cd-k", type=int, default=None,
                   help=f"Gibbs steps per update (default {d.cd_k})")
    p.add_argument("--past-noise", type=float, default=None,
                   help="std of Gaussian noise added to the conditioning frames, in normalised "
                        f"units (default {d.past_noise:g}; the shipped model used 0.5)")
    p.add_argument("--affect-jitter", type=float, default=None,
                   help="uniform noise +-J added to the valence and arousal labels, so the model "
                        f"sees values between and beyond 1/2/3 (default {d.affect_jitter:g})")
    p.add_argument("--balance-affect", type=float, default=None,
                   help="0..1: draw windows by (frames of their valence/arousal zone)^-B, so "
                        f"rare affect styles are seen as often as common ones at 1 "
                        f"(default {d.balance_affect:g})")
    p.add_argument("--rollout-steps", type=int, default=None,
                   help="R: condition part of each minibatch on R frames the model generated "
                        f"itself, so it learns to recover from its own drift (default "
                        f"{d.rollout_steps}: recorded pasts only)")
    p.add_argument("--rollout-fraction", type=float, default=None,
                   help="share of each minibatch's windows given such a past (default "
                        f"{d.rollout_fraction:g})")
    p.add_argument("--free-weight", type=float, default=None,
                   help="W: penalise persistent free-running chains under random descriptors of "
                        "the whole request box for leaving the data's feature ranges or standing "
                        f"still, times W (walknet.freerun; default {d.free_weight:g}: off)")
    p.add_argument("--free-chains", type=int, default=None,
                   help=f"how many such chains (default {d.free_chains})")
    p.add_argument("--free-steps", type=int, default=None,
                   help=f"frames each chain runs, and is penalised over, per minibatch "
                        f"(default {d.free_steps})")
    p.add_argument("--free-life", type=int, default=None,
                   help=f"frames before a chain restarts from a recorded window under a new "
                        f"descriptor (default {d.free_life})")
    p.add_argument("--free-margin", type=float, default=None,
                   help="widen the data's range of each feature by this fraction of it before "
                        f"the penalty applies (default {d.free_margin:g})")
    p.add_argument("--free-as-generated", action="store_const", const=True, default=None,
                   help="run those chains under the gains the generator gives their descriptors "
                        "(gains bounded, coupling held, the generator's defaults) instead of the "
                        "model's raw ones; measured: fewer stable corners, 66 of 80 against 72, "
                        "so off by default")
    p.add_argument("--init", type=Path, default=None,
                   help="start from this checkpoint's weights (fine-tuning on the same data, "
                        "skeleton, features and labels) instead of random ones")
    p.add_argument("--seed", type=int, default=None, help=f"default {d.seed}")
    p.add_argument("--threads", type=int, default=None,
                   help=f"torch threads; the same seed and threads give the same weights "
                        f"(default {d.threads})")
    p.add_argument("--hidden", type=int, default=150, help="hidden units (default 150)")
    p.add_argument("--factors", type=int, default=400, help="factors per interaction (default 400)")
    p.add_argument("--labels", type=Path, default=None,
                   help="labelling table JSON (default: the shipped walknet/data/labels.json)")
    p.add_argument("--skeleton", default=None,
                   help="skeleton fingerprint to keep when DATA mixes skeletons")
    p.add_argument("--slim", action="store_true",
                   help="also write CKPT without the optimiser state when done (smaller, for "
                        "shipping; cannot be resumed)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar; a log line per finished epoch instead")
    p.set_defaults(func=run_train)

    g = subparsers.add_parser(
        "generate", help="generate a walk as BVH",
        description="Run the FCRBM forward under one descriptor and write the walk as BVH.")
    g.add_argument("--seconds", type=float, required=True, help="length of the walk")
    g.add_argument("--valence", type=float, default=2.0, help="0..4 (1 low, 2 neutral, 3 high)")
    g.add_argument("--arousal", type=float, default=2.0, help="0..4 (1 low, 2 neutral, 3 high)")
    g.add_argument("--direction", type=float, default=0.0,
                   help="-1..1, positive turns to the subject's right")
    g.add_argument("--signature", default="neutral",
                   help="signature weights NAME:W,... (e.g. neutral:0.5,feminine:0.5)")
    g.add_argument("--function", default="walk", help="function weights NAME:W,... (walk, run)")
    g.add_argument("--checkpoint", type=Path, default=None,
                   help="checkpoint (default: the shipped walknet/data/default.safetensors)")
    g.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    g.add_argument("--clamp", action="store_true",
                   help="clamp out-of-range descriptor values instead of refusing them")
    add_sampling_options(g)
    g.add_argument("--out", type=Path, required=True, help="BVH file to write")
    g.add_argument("--json", type=Path, default=None,
                   help="also write the root path (per-frame time, x, z, yaw) as JSON")
    g.set_defaults(func=run_generate)


# --- train ------------------------------------------------------------------------------------


def run_train(args) -> int:
    import torch

    from apps.cli import UserError
    from walknet.corpus import Corpus
    from walknet.fcrbm import FCRBMConfig
    from walknet.train import TrainConfig, TrainingData, resume, train

    given = {field: getattr(args, opt) for opt, field in _TRAIN_FLAGS.items()
             if getattr(args, opt) is not None}
    if args.resume and args.init is not None:
        raise UserError("--init starts a new training from a checkpoint's weights; --resume "
                        "continues the one in --out: give one of them")
    if args.init is not None and not args.init.exists():
        raise UserError(f"--init: no checkpoint at {args.init}")
    if args.resume and not args.out.exists():
        raise UserError(f"--resume: no checkpoint at {args.out} to continue")
    if not args.resume and args.out.exists():
        log.info("%s exists and will be replaced when the first epoch ends", args.out)
    torch.set_num_threads(given.get("threads", TrainConfig.threads))
    corpus = Corpus.from_folder(args.data, labels=args.labels, progress=not args.no_progress,
                                skeleton=args.skeleton)
    data = TrainingData.from_corpus(corpus)
    log.info("%d takes, %d frames, %d windows of %d features (skeleton %s)", len(corpus.takes),
             corpus.num_frames, data.num_windows, data.spec.num_features,
             corpus.skeleton.fingerprint())
    if args.resume:
        from walknet.checkpoint import Checkpoint

        saved = Checkpoint.load(args.out).train_state
        if saved is not None:
            differ = {k: (saved["config"].get(k), v) for k, v in given.items()
                      if saved["config"].get(k) != v}
            if differ:
                raise UserError("--resume continues the saved settings; these differ: " + ", ".join(
                    f"{k} saved {a!r}, given {b!r}" for k, (a, b) in differ.items()))
        ck = resume(data, args.out, epochs=args.epochs, progress=not args.no_progress)
    else:
        if args.epochs is not None:
            given["epochs"] = args.epochs
        config = TrainConfig(**given)
        init = None
        if args.init is not None:
            from walknet.checkpoint import Checkpoint

            init = Checkpoint.load(args.init)
            have = (init.fcrbm.n_hidden, init.fcrbm.n_factors)
            if (args.hidden, args.factors) != have:
                raise UserError(f"--init {args.init} has {have[0]} hidden units and {have[1]} "
                                f"factors; --hidden {args.hidden} --factors {args.factors} "
                                "cannot change them")
            model = None
        else:
            model = FCRBMConfig(n_visible=data.spec.num_features, n_context=data.table.size,
                                n_hidden=args.hidden, n_factors=args.factors,
                                n_past=data.n_past)
        ck = train(data, args.out, config, model, progress=not args.no_progress, init=init)
    if args.slim:
        ck.stripped().save(args.out)
    r = ck.record
    print(f"wrote {args.out}: {r['epochs']} epochs on {r['takes']} takes ({r['windows']} windows) "
          f"in {r['wall_time_s']:.0f} s, final reconstruction error {r['final_recon_error']:.4f}")
    return 0


# --- generate ---------------------------------------------------------------------------------


def add_sampling_options(parser) -> None:
    """The GeneratorConfig options that ``generate`` and ``eval`` share."""
    parser.add_argument("--n-gibbs", type=int, default=None,
                        help="sampled Gibbs iterations per frame (default: GeneratorConfig's)")
    parser.add_argument("--foot-lock", action="store_true",
                        help="shift the root so a planted foot stays put (walknet.footlock): "
                             "less kinematic foot sliding, a jerkier root")
    parser.add_argument("--unbounded-gains", action="store_true",
                        help="let the model's factor gains follow the descriptor linearly beyond "
                             "the range the training descriptors gave them (GeneratorConfig("
                             "bound_gains=False); by default each stops at its trained extreme)")
    parser.add_argument("--extrapolate-coupling", action="store_true",
                        help="beyond the labels' valence and arousal (1-3), let the visible-hidden "
                             "gains and static biases follow the descriptor too "
                             "(GeneratorConfig(hold_coupling=False); by default they stay at the "
                             "labels' range and only the past's gains extrapolate)")
    parser.add_argument("--no-freeze-watchdog", action="store_true",
                        help="let a figure whose body has stopped moving stand frozen instead of "
                             "re-seeding it (GeneratorConfig(freeze_s=0); walknet eval's "
                             "stability check always runs without the watchdog)")


def generator_config(args):
    from apps.cli import UserError
    from walknet.generator import GeneratorConfig

    if args.n_gibbs is not None and args.n_gibbs < 0:
        raise UserError(f"--n-gibbs must be >= 0, got {args.n_gibbs}")
    kw = {} if args.n_gibbs is None else {"n_gibbs": args.n_gibbs}
    if args.no_freeze_watchdog:
        kw["freeze_s"] = 0.0
    return GeneratorConfig(foot_lock=args.foot_lock, bound_gains=not args.unbounded_gains,
                           hold_coupling=not args.extrapolate_coupling, **kw)


def requested_descriptor(args, table):
    """The descriptor the generate flags ask for, validated against ``table`` (clamped with
    --clamp), so a bad request fails before any work, with the field named."""
    from walknet.descriptor import Descriptor

    desc = Descriptor(direction=args.direction, valence=args.valence, arousal=args.arousal,
                      signature=parse_weights(args.signature, "signature"),
                      function=parse_weights(args.function, "function"))
    return desc.validated(table, clamp=args.clamp)


def parse_weights(text: str, what: str) -> dict[str, float]:
    """'a:0.5,b:0.5' or 'a' -> {'a': 0.5, 'b': 0.5}; a bare name weighs 1."""
    from apps.cli import UserError

    out: dict[str, float] = {}
    for part in text.split(","):
        part = part.strip()
        if not part:
            raise UserError(f"--{what}: empty entry in {text!r} (expected NAME:W,...)")
        name, sep, w = part.partition(":")
        name = name.strip()
        if not name:
            raise UserError(f"--{what}: missing name in {part!r} (expected NAME:W)")
        if name in out:
            raise UserError(f"--{what}: {name!r} given twice")
        try:
            out[name] = float(w) if sep else 1.0
        except ValueError:
            raise UserError(f"--{what}: weight of {name!r} must be a number, got {w!r}") from None
    return out


def run_generate(args) -> int:
    from apps.cli import UserError
    from walknet.bvh import Motion, write_bvh
    from walknet.checkpoint import Checkpoint, default_checkpoint_path
    from walknet.generator import Generator

    if not args.seconds > 0:
        raise UserError(f"--seconds must be positive, got {args.seconds}")
    path = args.checkpoint or default_checkpoint_path()
    ck = Checkpoint.load(path)
    used = requested_descriptor(args, ck.table)
    gen = Generator(ck, rng=args.seed, config=generator_config(args))
    frames = max(1, round(args.seconds * gen.fps))
    poses, path_rows = [], []
    for t in range(frames):
        poses.append(gen.step(used))
        s = gen.state
        path_rows.append({"t": round(t / gen.fps, 6), "x": s.x, "z": s.z, "yaw": s.yaw})
    motion = Motion.from_poses(poses, gen.fps, source="walknet generate")
    write_bvh(args.out, motion)
    if args.json is not None:
        doc = {"fps": gen.fps, "frames": frames, "descriptor": used.to_dict(),
               "checkpoint": str(path), "seed": args.seed, "reseeds": gen.reseeds,
               "freezes": gen.freezes,
               "generator": gen.config.to_dict(), "root": path_rows}
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, args.json)
    print(f"wrote {args.out}: {frames} frames ({frames / gen.fps:.2f} s at {gen.fps:g} fps), "
          f"{gen.reseeds} re-seeds ({gen.freezes} of them frozen figures)")
    return 0
