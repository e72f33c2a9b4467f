"""Stance anchoring (physics/anchor.py) as a specification: which foot stands, how the reference
is moved so that foot neither slides nor hovers, and how the Tracker applies and reports it.

Runs on a synthetic walk posed on a humanoid built for it; no ../shared needed.
"""
from __future__ import annotations

import numpy as np
import pytest

from physics.anchor import AnchorConfig, StanceAnchor, stance_correction, stance_weights
from physics.frames import motion_to_qpos, vec_to_mj
from physics.mjcf import build_humanoid, load_humanoid
from physics.repair import clearance, foot_bodies, subtree_geoms
from physics.tracking import Tracker, TrackerConfig
from walknet.bvh import Motion
from walknet.synthetic import make_walk

CFG = AnchorConfig()


@pytest.fixture(scope="module")
def humanoid():
    walk = make_walk(seconds=3.0)
    return load_humanoid(build_humanoid(walk.skeleton, None, walk))


def shifted(motion: Motion, velocity=(0.0, 0.0, 0.0), lift: float = 0.0) -> Motion:
    """``motion`` with its root dragged at ``velocity`` (m/s, library frame) and raised ``lift``
    metres: the stance feet then slide at that velocity, or hover."""
    out = Motion(motion.skeleton, motion.rotations.copy(), motion.translations.copy(),
                 motion.fps, motion.source)
    t = np.arange(motion.num_frames)[:, None] / motion.fps
    out.translations[:, 0] += t * np.asarray(velocity) + np.array([0.0, lift, 0.0])
    return out


def stance_slip(humanoid, qpos: np.ndarray, fps: float) -> tuple[float, float]:
    """(median floor-plane speed of the lower foot's lowest point between frames, m/s; median
    height of that point, m) over a take's frames: how much its standing foot slides, hovers."""
    import mujoco

    m = humanoid.model
    d = mujoco.MjData(m)
    feet = foot_bodies(m, humanoid.layout.sole_geoms)
    geoms = [subtree_geoms(m, b) for b in feet]
    floor = [g for g in range(m.ngeom) if m.geom_bodyid[g] == 0]
    lows, points = [], []
    for q in qpos:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        got = [clearance(m, d, g, floor) for g in geoms]
        f = int(np.argmin([c for c, _, _ in got]))
        lows.append(got[f][0])
        points.append((f, got[f][2]))
    speeds = [np.linalg.norm(p1[:2] - p0[:2]) * fps
              for (f0, p0), (f1, p1) in zip(points[:-1], points[1:]) if f0 == f1]
    return float(np.median(speeds)), float(np.median(lows))


# --------------------------------------------------------------------------------------------
# Which foot stands


def test_the_slower_foot_stands_and_a_foot_skimming_past_it_does_not():
    w = stance_weights(np.array([0.2, 3.0]), np.array([0.0, 0.005]), CFG)
    assert w[0] == 1.0 and w[1] == 0.0


def test_both_feet_stand_in_double_support():
    w = stance_weights(np.array([0.1, 0.2]), np.array([0.0, 0.01]), CFG)
    np.testing.assert_allclose(w, [1.0, 1.0])


def test_no_foot_stands_in_flight_and_the_weights_fade_between():
    assert not stance_weights(np.array([3.0, 4.0]), np.array([0.0, 0.1]), CFG).any()
    assert not stance_weights(np.array([0.1, 4.0]), np.array([0.2, 0.3]), CFG).any()
    middle = stance_weights(np.array([2.0, 4.0]), np.array([0.0, 0.3]), CFG)
    assert 0.0 < middle[0] < 1.0


def test_the_correction_is_the_standing_feet_mean_faded_where_they_stand_less():
    vel = np.array([[1.0, 0.0], [3.0, 1.0]])
    slip, above = stance_correction(vel, np.array([0.02, 0.04]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(slip, [2.0, 0.5])
    assert above == pytest.approx(0.03)
    slip, above = stance_correction(vel, np.array([0.02, 0.04]), np.array([0.5, 0.0]))
    np.testing.assert_allclose(slip, [0.5, 0.0])      # half a stance: half the slip
    assert above == pytest.approx(0.01)


@pytest.mark.parametrize("bad", [dict(flight_speed=(2.0, 1.0)), dict(other_height=(-0.1, 0.1)),
                                 dict(vertical_deadband=-0.01)])
def test_bad_bands_are_refused(bad):
    with pytest.raises(ValueError, match="AnchorConfig"):
        AnchorConfig(**bad)


# --------------------------------------------------------------------------------------------
# Anchoring a reference


def test_a_sliding_walk_is_anchored_to_its_stance_foot(humanoid):
    walk = make_walk(seconds=3.0, speed=1.0)
    drag = shifted(walk, velocity=(0.6, 0.0, 0.0))      # the feet skate 0.6 m/s forward
    q = motion_to_qpos(humanoid.layout, drag.rotations, drag.translations)
    before, _ = stance_slip(humanoid, q, walk.fps)
    anchored, offsets = StanceAnchor(humanoid.model, humanoid.layout.sole_geoms).anchor_all(
        q, walk.fps)
    after, _ = stance_slip(humanoid, anchored, walk.fps)
    assert before > 0.5
    assert after < 0.25 * before
    # The path loses about what the drag added: 0.6 m/s, along the library's +x.
    lost = (offsets[-1] - offsets[0]) / (len(q) / walk.fps)
    assert lost[0] == pytest.approx(-vec_to_mj(np.array([0.6, 0, 0]))[0], abs=0.15)
    # Joint angles are untouched: only the root moves.
    np.testing.assert_array_equal(anchored[:, 3:], q[:, 3:])


def test_a_hovering_walk_is_put_down_to_within_the_deadband(humanoid):
    walk = make_walk(seconds=2.0, speed=1.0)
    base = motion_to_qpos(humanoid.layout, walk.rotations, walk.translations)
    _, on_floor = stance_slip(humanoid, base, walk.fps)
    hover = shifted(walk, lift=0.05)
    q = motion_to_qpos(humanoid.layout, hover.rotations, hover.translations)
    anchor = StanceAnchor(humanoid.model, humanoid.layout.sole_geoms)
    anchored, offsets = anchor.anchor_all(q, walk.fps)
    _, height = stance_slip(humanoid, anchored, walk.fps)
    assert height == pytest.approx(on_floor + CFG.vertical_deadband, abs=0.01)
    assert np.median(offsets[:, 2]) < -0.03
    flat = StanceAnchor(humanoid.model, humanoid.layout.sole_geoms, AnchorConfig(vertical=False))
    assert not flat.anchor_all(q, walk.fps)[1][:, 2].any()


def test_anchoring_is_causal_so_a_stream_is_anchored_as_the_whole_take(humanoid):
    walk = shifted(make_walk(seconds=1.5), velocity=(0.4, 0.0, 0.1))
    q = motion_to_qpos(humanoid.layout, walk.rotations, walk.translations)
    anchor = StanceAnchor(humanoid.model, humanoid.layout.sole_geoms)
    whole, _ = anchor.anchor_all(q, walk.fps)
    anchor.reset()
    stream = np.array([anchor(frame, walk.fps) for frame in q])
    np.testing.assert_allclose(stream, whole)
    prefix, _ = anchor.anchor_all(q[:20], walk.fps)
    np.testing.assert_allclose(prefix, whole[:20])


# --------------------------------------------------------------------------------------------
# In the Tracker


def test_the_balance_mode_anchors_and_reports_it_while_pd_follows_the_input(humanoid):
    walk = shifted(make_walk(seconds=1.0, speed=1.0), velocity=(0.5, 0.0, 0.0))
    frames = 12
    balance = Tracker(humanoid.model, walk, TrackerConfig(mode="balance")).run(max_frames=frames)
    pd = Tracker(humanoid.model, walk, TrackerConfig(mode="pd")).run(max_frames=frames)
    assert balance.anchor.shape == (frames + 1, 3)
    assert np.abs(balance.anchor[-1, 0]) > 0.05       # the skate taken out of the path
    assert not pd.anchor.any()
    assert pd.follow.shape == (frames + 1, 3) and not pd.follow.any()
    # The placed reference is the input moved by the anchoring (and the floor placement).
    root = humanoid.layout.skeleton.index(humanoid.layout.carriers[0] if humanoid.layout.carriers
                                          else humanoid.layout.root)
    moved = balance.placed.translations[:, root] - balance.kinematic.translations[:, root]
    moved[:, 1] -= Tracker(humanoid.model, walk, TrackerConfig(mode="balance")).height_offset
    np.testing.assert_allclose(moved, balance.anchor + balance.follow, atol=1e-9)
    off = Tracker(humanoid.model, walk, TrackerConfig(mode="balance", anchor_stance=False))
    assert not off.run(max_frames=frames).anchor.any()


def test_a_live_stream_is_anchored_like_the_same_motion(humanoid):
    walk = shifted(make_walk(seconds=1.0, speed=1.0), velocity=(0.5, 0.0, 0.0))

    class Stream:
        skeleton, fps = walk.skeleton, walk.fps

        def __init__(self):
            self.i = 0

        def step(self):
            self.i += 1
            return walk.frame(min(self.i - 1, walk.num_frames - 1))

    cfg = TrackerConfig(mode="pd", anchor_stance=True, place_on_floor=False)
    motion = Tracker(humanoid.model, walk, cfg)
    live = Tracker(humanoid.model, Stream(), cfg)
    a = motion.run(max_frames=10).anchor
    b = live.run(max_frames=10).anchor
    np.testing.assert_allclose(b, a, atol=1e-9)


def test_a_bad_anchor_setting_is_refused():
    with pytest.raises(ValueError, match="anchor_stance"):
        TrackerConfig(anchor_stance="yes").validated()
    with pytest.raises(ValueError, match="AnchorConfig"):
        TrackerConfig(anchor={"vertical": False}).validated()
