"""The viewer's per-frame loop with a real (tiny, freshly trained) model and real MuJoCo tracking:
the descriptor set at the panel reaches the generator, the ghost follows its toggle, the character
is drawn where the simulation has it, recordings have every frame, and crowds are one batch.
"""
from __future__ import annotations

import math
from collections import deque

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
from _model_helpers import train_tiny
from imgui_bundle import imgui

from apps.viewer.camera import project
from apps.viewer.compose import ViewerFrame
from apps.viewer.drivers import Timeline
from apps.viewer.headless import Offscreen, run_headless
from apps.viewer.session import (HISTORY_FRAMES, LOOKAHEAD, PhysicsFactory, Session,
                                 crowd_spots, place_pose)
from apps.viewer.shapes import GeomReader
from walknet.descriptor import Descriptor
from walknet.generator import BatchGenerator, Generator

W, H = 160, 120


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.set_num_threads(1)
    return train_tiny(tmp_path_factory.mktemp("viewer") / "tiny.safetensors")


@pytest.fixture(scope="module")
def physics(checkpoint):
    return PhysicsFactory(checkpoint.skeleton,
                          lambda: Generator(checkpoint, rng=99).generate(Descriptor(), 60))


def session(checkpoint, n=1, physics=None, **kw):
    return Session(BatchGenerator(checkpoint, n, rng=3), tracker_factory=physics, **kw)


class CountingSource(BatchGenerator):
    calls = 0

    def step(self, descriptors, clamp=False):
        CountingSource.calls += 1
        return super().step(descriptors, clamp)


def test_the_panels_descriptor_reaches_the_generator(checkpoint, ctx):
    clicked, untouched = session(checkpoint), session(checkpoint)
    target = Offscreen(ctx, (400, 600))
    view = ViewerFrame(ctx)
    io = view.panel.io

    def frame(s, with_view=True):
        s.step()
        if with_view:
            target.use()
            view.draw(s, target.size, 1 / 30)
        return s.agents[0].target.rotations.copy()

    for _ in range(3):
        assert np.array_equal(frame(clicked), frame(untouched, False))
    # A person clicks the "happy" zone (high valence, high arousal) over the next frames.
    x0, y0, x1, y1 = view.panel.rects["zone 3 3"]
    imgui.set_current_context(view.panel.imgui)
    io.add_mouse_pos_event((x0 + x1) / 2, (y0 + y1) / 2)
    frame(clicked), frame(untouched, False)
    io.add_mouse_button_event(0, True)
    frame(clicked), frame(untouched, False)
    io.add_mouse_button_event(0, False)
    frame(clicked), frame(untouched, False)
    assert (clicked.controls.descriptor.valence, clicked.controls.descriptor.arousal) == (3, 3)
    after = [np.abs(frame(clicked) - frame(untouched, False)).max() for _ in range(5)]
    assert max(after) > 1e-3, "the next frames must change with the new descriptor"
    assert untouched.agents[0].descriptor.valence == 2.0


def render(view, target, s):
    target.use()
    vp = view.draw(s, target.size, 1 / 30)
    return target.read(), vp


def test_the_simulated_character_is_drawn_where_the_simulation_has_it(checkpoint, physics, ctx):
    s = session(checkpoint, physics=physics)
    for _ in range(10):
        s.step()
    a = s.agents[0]
    assert a.physical and a.sim is not None
    view, target = ViewerFrame(ctx, panel=False), Offscreen(ctx, (W, H))
    s.controls.ghost = False
    image, vp = render(view, target, s)
    torso = a.tracker.data.xpos[a.tracker.root_body]
    u, v = np.round(project(torso[None], vp, W, H)[0]).astype(int)
    r, g, b = image[v, u].astype(int)
    assert r > b + 50 and r > 100, f"expected the character's colour at its root, got {(r, g, b)}"
    # Far to the side of the character there is only floor.
    side = project((torso + [3.0, 0, -torso[2]])[None], vp, W, H)[0]
    if 0 <= side[0] < W and 0 <= side[1] < H:
        r, g, b = image[int(side[1]), int(side[0])].astype(int)
        assert abs(r - b) < 40


def test_the_ghost_appears_and_disappears_with_its_toggle(checkpoint, physics, ctx):
    s = session(checkpoint, physics=physics)
    for _ in range(8):
        s.step()
    view, target = ViewerFrame(ctx, panel=False), Offscreen(ctx, (W, H))
    s.controls.ghost = True
    shown, _ = render(view, target, s)
    s.controls.ghost = False
    hidden, _ = render(view, target, s)
    s.controls.ghost = True
    again, _ = render(view, target, s)
    changed = np.abs(shown.astype(int) - hidden).sum(-1) > 20
    assert changed.sum() > 20, "the ghost should cover some pixels"
    assert np.array_equal(shown, again)
    # Ghost pixels are bluer than what they cover.
    assert (shown[changed][:, 2].astype(int) - hidden[changed][:, 2]).mean() > 0


def test_a_headless_recording_has_one_frame_per_generated_frame(checkpoint, physics, ctx, tmp_path):
    s = session(checkpoint, physics=physics)
    out, shot = tmp_path / "walk.mp4", tmp_path / "last.png"
    result = run_headless(s, 1.0, size=(W, H), record=out, screenshot=shot, progress=False, ctx=ctx)
    assert result.frames == 30
    reader = imageio.get_reader(out)
    frames = [f for f in reader]
    assert len(frames) == 30 and frames[0].shape == (H, W, 3)
    assert imageio.imread(shot).shape == (H, W, 3)
    assert math.isfinite(result.figures.physics_ms) and result.figures.physical == 1


def test_a_crowd_is_one_batched_call_with_physics_for_some(checkpoint, physics, ctx):
    CountingSource.calls = 0
    n = 5
    s = Session(CountingSource(checkpoint, n, rng=0),
                descriptors=[Descriptor(valence=1 + i % 3) for i in range(n - 1)],
                tracker_factory=physics)
    s.config.max_physical = 2
    for _ in range(40):
        s.step()
    assert CountingSource.calls == 40
    fig = s.figures()
    assert fig.agents == n and 1 <= fig.physical <= 2
    # Each agent walks from its own spot: no two agents share a place.
    roots = np.array([a.shown_world[s.skeleton.root_index()][[0, 2]] for a in s.agents])
    gaps = np.linalg.norm(roots[:, None] - roots[None], axis=-1) + np.eye(n) * 99
    assert gaps.min() > 1.0
    image, _ = render(ViewerFrame(ctx, panel=False), Offscreen(ctx, (W, H)), s)
    assert image.std() > 5


def test_physics_follows_its_toggles(checkpoint, physics):
    s = session(checkpoint, physics=physics)
    s.step()
    s.step()
    assert s.agents[0].tracker.mode == "assist"
    s.controls.physics = False
    s.step()
    assert not s.physical and s.agents[0].sim is None
    s.controls.physics, s.controls.assist = True, False
    s.step()
    assert s.agents[0].tracker.mode == "pd"
    # Switching the assist keeps the same simulation going: no rebuild, no snap to the target.
    tracker = s.agents[0].tracker
    frames = tracker.frame
    s.controls.assist = True
    s.step()
    assert s.agents[0].tracker is tracker and tracker.mode == "assist"
    assert tracker.frame == frames + 1
    # A session runs for hours: its trackers keep a bounded history (physics.records).
    assert tracker.config.history_frames == HISTORY_FRAMES


def test_the_balance_toggle_tracks_with_joint_torques_only_and_back(checkpoint, physics):
    s = session(checkpoint, physics=physics)
    s.controls.balance = True
    for _ in range(4):
        s.step()
    tracker = s.agents[0].tracker
    assert tracker.mode == "balance" and tracker.frame >= 2
    assert not tracker.assist_forces or max(tracker.assist_forces) == 0.0
    # Balance keeps state of its own: switching to or from it builds a new tracker.
    s.controls.balance = False
    s.step()
    assert s.agents[0].tracker is not tracker and s.agents[0].tracker.mode == "assist"


class RecordingStream(deque):
    """An agent's stream that remembers every pose the session puts in."""

    def __init__(self, maxlen):
        super().__init__(maxlen=maxlen)
        self.made = []

    def append(self, pose):
        self.made.append(pose)
        super().append(pose)


def balance_session(checkpoint, factory, frames):
    s = session(checkpoint, physics=factory)
    s.controls.balance = True
    a = s.agents[0]
    a.stream = RecordingStream(a.stream.maxlen)
    for _ in range(frames):
        s.step()
    return a


def test_a_balance_tracked_figure_sees_the_generator_two_frames_ahead(checkpoint, physics):
    # The generator runs LOOKAHEAD frames ahead of the figure: once the stream has run that far
    # (the figure holds its first pose meanwhile), the tracker simulates the pose made LOOKAHEAD
    # frames ago, holds the newer ones ahead of it (the controller sees landings coming), and
    # the ghost shown is the frame the figure is at.
    a = balance_session(checkpoint, physics, 8)
    made, tracker = a.stream.made, a.tracker
    assert tracker.config.balance.stream_lookahead == LOOKAHEAD == 2
    assert a.target is tracker.target_pose is made[-1 - LOOKAHEAD]
    assert [pose for pose, _ in tracker._ahead] == made[-LOOKAHEAD:]


def test_without_a_lookahead_the_balance_figure_is_on_the_newest_frame(checkpoint):
    factory = PhysicsFactory(checkpoint.skeleton,
                             lambda: Generator(checkpoint, rng=99).generate(Descriptor(), 60),
                             lookahead=0)
    a = balance_session(checkpoint, factory, 5)
    assert a.tracker.config.balance.stream_lookahead == 0
    assert a.target is a.tracker.target_pose is a.stream.made[-1]
    with pytest.raises(ValueError, match="lookahead"):
        PhysicsFactory(checkpoint.skeleton, lookahead=-1)


def test_the_foot_lock_toggle_reaches_the_generator_and_keeps_the_walk_in_place(checkpoint):
    s = session(checkpoint)
    s.step()
    assert not s.source.foot_lock
    before = s.state(s.agents[0])
    s.controls.handle_key("f")
    s.step()
    assert s.source.foot_lock
    after = s.state(s.agents[0])
    # No jump on switching: one frame's travel at most.
    assert np.hypot(after.x - before.x, after.z - before.z) < 0.2
    s.controls.foot_lock = False
    s.step()
    assert not s.source.foot_lock


def test_reset_replays_the_walk_from_the_start(checkpoint):
    s = session(checkpoint)
    first = [s.step() or s.agents[0].target.rotations.copy() for _ in range(3)]
    s.controls.handle_key("r")
    again = [s.step() or s.agents[0].target.rotations.copy() for _ in range(3)]
    assert all(np.allclose(a, b) for a, b in zip(first, again))
    assert s.frame == 3 and len(s.agents[0].trail) == 3


def test_a_timeline_drives_the_descriptor_and_its_path_the_direction(checkpoint):
    tl = Timeline.from_dict({"format": "walknet-timeline/1",
                             "events": [{"t": 0.5, "set": {"valence": 3, "arousal": 1}}],
                             "path": {"waypoints": [[3.0, 0.0], [3.0, 10.0]]}}, checkpoint.table)
    s = session(checkpoint, timeline=tl)
    for _ in range(10):
        s.step()
    assert s.controls.descriptor.valence == 2.0
    for _ in range(10):
        s.step()
    d = s.controls.descriptor
    assert (d.valence, d.arousal) == (3.0, 1.0)
    # The path lies to the subject's left (+X when facing +Z): the follower turns left.
    assert d.direction < -0.3
    assert s.agents[0].descriptor is d


def test_place_pose_moves_the_whole_body_rigidly(checkpoint):
    pose = Generator(checkpoint).step()
    moved = place_pose(pose, 2.0, -1.0, math.pi / 2)
    a, b = pose.world_positions(), moved.world_positions()
    assert np.allclose(np.linalg.norm(a - a[0], axis=1), np.linalg.norm(b - b[0], axis=1))
    root = pose.skeleton.root_index()
    # A quarter turn about +Y sends +Z to +X, then the shift.
    expected = np.array([a[root, 2] + 2.0, a[root, 1], -a[root, 0] - 1.0])
    assert np.allclose(b[root], expected)
    assert len(set(crowd_spots(9))) == 9


def test_a_broken_physics_factory_falls_back_to_kinematics(checkpoint):
    def broken(*_):
        raise ValueError("no humanoid for this skeleton")

    s = session(checkpoint, physics=broken)
    s.step()
    s.step()
    assert not s.physical and not s.controls.physics
    assert any("no humanoid" in n for n in s.figures().notes)


def test_kinematic_agents_wear_the_humanoids_own_geoms_at_their_pose(checkpoint, physics):
    from apps.viewer.session import ModelPoser
    from physics.frames import vec_to_mj

    pose = Generator(checkpoint, rng=5).step()
    poser = ModelPoser(physics.humanoid())
    (shapes,) = poser.shapes([pose], (0.5, 0.5, 0.5, 1.0))
    assert len(shapes) == len(GeomReader(poser.model).ids)
    ids = poser.humanoid.site_ids
    body = ids >= 0
    joints = vec_to_mj(pose.world_positions())[body]
    assert np.abs(poser.data.site_xpos[ids[body]] - joints).max() < 0.02
    # Without physics in the session, the same walk is drawn from bones.
    s = session(checkpoint)
    s.step()
    assert s.poser() is None and len(s.scene().solid) > 10
