"""``walknet view``: the interactive viewer, or the same picture rendered offscreen (--headless)."""
from __future__ import annotations

import logging
import random
from pathlib import Path

log = logging.getLogger("walknet.cli")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="steer a walking agent in the viewer (or render it offscreen)",
        description="Open the viewer: the default model walks, a MuJoCo humanoid tracks it; the "
                    "panel and the keyboard set direction, valence, arousal, signature and "
                    "walk/run. --headless renders the same picture offscreen through EGL.")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="model (default: the shipped walknet/data/default.safetensors)")
    p.add_argument("--crowd", type=int, default=1, metavar="N",
                   help="N agents with their own descriptors, generated in one batch; physics for "
                        "as many as stay real time (default 1)")
    p.add_argument("--headless", action="store_true", help="render offscreen (no display needed)")
    p.add_argument("--seconds", type=float, default=None,
                   help="length of the walk (required with --headless; closes the window after "
                        "that many seconds otherwise)")
    p.add_argument("--script", type=Path, default=None,
                   help="timeline JSON setting the descriptor over time (see apps/viewer/drivers.py)")
    p.add_argument("--follow", action="store_true",
                   help="steer along a figure-8 path from the start (the path follower)")
    p.add_argument("--record", type=Path, default=None, help="write an mp4 of every frame")
    p.add_argument("--screenshot", type=Path, default=None, help="write the last frame as PNG")
    p.add_argument("--size", default="1280x720", help="picture size WIDTHxHEIGHT (default 1280x720)")
    p.add_argument("--no-physics", action="store_true", help="kinematic only (no MuJoCo tracking)")
    p.add_argument("--pd", action="store_true", help="track with PD only (no assist forces)")
    p.add_argument("--balance", action="store_true",
                   help="track with the balance controller: joint torques only, no assist "
                        "(physics/balance.py; the panel's balance toggle)")
    p.add_argument("--lookahead", type=int, default=None, metavar="FRAMES",
                   help="frames the generator runs ahead of a balance-tracked figure, so the "
                        "controller sees landings coming (BalanceConfig.stream_lookahead; "
                        "default 2, as walknet track --generate; 0: none, the figure on the "
                        "newest frame)")
    p.add_argument("--no-ghost", action="store_true", help="hide the kinematic target")
    p.add_argument("--foot-lock", action="store_true",
                   help="start with the foot lock on (F toggles it: walknet.footlock)")
    p.add_argument("--no-panel", action="store_true", help="hide the control panel")
    p.add_argument("--seed", type=int, default=0, help="sampling seed of agent 0 (default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (headless)")
    p.set_defaults(func=run_view)


def _size(text: str) -> tuple[int, int]:
    from apps.cli import UserError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--size must look like 1280x720, got {text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise UserError(f"--size must be between 16x16 and 8192x8192, got {text!r}")
    return w, h


def crowd_descriptors(n: int, table, seed: int = 0):
    """Descriptors for crowd agents 1..n-1: each its own affect zone and signature mix (a main
    signature with a second one mixed in), one in six running."""
    from walknet.descriptor import Descriptor

    rng = random.Random(seed)
    out = []
    for i in range(1, n):
        zone = rng.randrange(9)
        main, other = rng.sample(table.signatures, 2) if len(table.signatures) > 1 else \
            (table.signatures[0],) * 2
        w = rng.uniform(0.6, 1.0)
        signature = {main: w, other: 1.0 - w} if other != main else {main: 1.0}
        function = "run" if "run" in table.functions and i % 6 == 5 else table.functions[0]
        out.append(Descriptor(direction=rng.uniform(-0.3, 0.3), valence=1 + zone % 3,
                              arousal=1 + zone // 3, signature=signature, function=function)
                   .validated(table))
    return out


def build_session(args):
    """The Session the options ask for (loads the checkpoint, the script, the generator)."""
    from apps.cli import UserError
    from apps.viewer.controls import Controls
    from apps.viewer.drivers import Timeline
    from apps.viewer.session import LOOKAHEAD, PhysicsFactory, Session
    from walknet.checkpoint import Checkpoint, default_checkpoint_path
    from walknet.descriptor import Descriptor
    from walknet.generator import BatchGenerator, Generator

    path = args.checkpoint or default_checkpoint_path()
    if not Path(path).exists():
        raise UserError(f"no model at {path}: pass --checkpoint, or train one with `walknet train`")
    if args.crowd < 1:
        raise UserError(f"--crowd must be at least 1, got {args.crowd}")
    if args.balance and args.pd:
        raise UserError("--balance and --pd are two tracking modes: pick one")
    checkpoint = Checkpoint.load(path)
    table = checkpoint.table
    timeline = Timeline.load(args.script, table) if args.script else None
    source = BatchGenerator(checkpoint, args.crowd, rng=args.seed)
    controls = Controls(table=table, physics=not args.no_physics, assist=not args.pd,
                        balance=args.balance,
                        ghost=not args.no_ghost, follow_path=args.follow,
                        foot_lock=args.foot_lock)
    physics = None
    if not args.no_physics:
        # A humanoid shaped by the model's own neutral walk when no shipped MJCF matches.
        try:
            physics = PhysicsFactory(checkpoint.skeleton, lambda: Generator(
                checkpoint, rng=args.seed + 10_000).generate(Descriptor(), 90),
                lookahead=LOOKAHEAD if args.lookahead is None else args.lookahead)
        except ValueError as e:
            raise UserError(f"--lookahead: {e}") from None
    return Session(source, controls, crowd_descriptors(args.crowd, table, args.seed),
                   tracker_factory=physics, timeline=timeline)


def run_view(args) -> int:
    import torch

    from apps.cli import UserError

    size = _size(args.size)
    if args.seconds is not None and not args.seconds > 0:
        raise UserError(f"--seconds must be positive, got {args.seconds}")
    if args.headless and args.seconds is None:
        raise UserError("--headless needs --seconds (how long a walk to render)")
    for out in (args.record, args.screenshot):
        if out is not None and not out.parent.resolve().is_dir():
            raise UserError(f"cannot write {out}: folder {out.parent} does not exist")
    # Generation, physics and a software rasteriser share few cores; torch's thread pool would
    # only fight llvmpipe's.
    torch.set_num_threads(1)

    if args.headless:
        from apps.viewer.headless import NoEGL, run_headless

        session = build_session(args)
        try:
            result = run_headless(session, args.seconds, size, record=args.record,
                                  screenshot=args.screenshot, panel=not args.no_panel,
                                  progress=not args.no_progress)
        except NoEGL as e:
            raise UserError(str(e)) from None
        print(f"{result.frames} frames in {result.wall_s:.1f} s ({result.fps:.1f} frames/s "
              f"offscreen)")
        for line in result.log_lines:
            print("  " + line)
        for what, p in (("video", result.video), ("screenshot", result.screenshot)):
            if p is not None:
                print(f"{what}: {p}")
        return 0

    from apps.viewer.window import NoDisplay, Window, check_display

    try:
        check_display()  # before loading anything: no display means one line, at once
        session = build_session(args)
        window = Window(session, size)
    except NoDisplay as e:
        raise UserError(str(e)) from None
    if args.no_panel:
        window.view.panel.visible = False
    if args.record:
        session.controls.recording = True
        window.record_path = args.record
    window.screenshot_path = args.screenshot
    window.run(args.seconds)
    for line in session.figures(window.view.render_ms).lines():
        print("  " + line)
    return 0
