"""The foot lock: a planted foot stays where it landed, and nothing but the root's floor path moves."""
from __future__ import annotations

import numpy as np
import pytest

from physics.metrics import motion_metrics
from walknet import Descriptor, Generator, GeneratorConfig
from walknet.bvh import Motion
from walknet.checkpoint import Checkpoint, default_checkpoint_path
from walknet.features import BatchPoseDecoder, FeatureSpec, RootState, motion_to_raw
from walknet.footlock import (ChainKinematics, FootLock, FootLockConfig, foot_point_joints,
                              lock_weights, planted_heights, root_shift,
                              stance_speed)
from walknet.synthetic import make_walk


def test_weights_are_one_for_a_slow_point_at_its_planted_height_and_fade_with_height_and_speed():
    cfg = FootLockConfig(height_margin=0.02, height_fade=0.05, slow_speed=0.5, fast_speed=1.5)
    planted = np.array([0.1, 0.04])
    heights = np.array([[0.11, 0.04], [0.135, 0.04], [0.2, 0.04], [0.1, 0.04]])
    speeds = np.array([[0.2, 0.4], [0.2, 1.0], [0.0, 1.5], [3.0, 0.0]])
    w = lock_weights(heights, planted, speeds, cfg)
    np.testing.assert_allclose(w, [[1.0, 1.0], [0.5, 0.5], [0.0, 0.0], [0.0, 1.0]])


def test_the_shift_cancels_one_planted_point_and_averages_two_that_disagree():
    disp = np.array([[[0.03, 0.0], [0.5, 0.5]], [[0.02, 0.0], [-0.02, 0.04]]])
    w = np.array([[1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(root_shift(disp, w), [[-0.03, 0.0], [0.0, -0.02]])
    # Half planted, half corrected; nothing planted, nothing moves.
    np.testing.assert_allclose(root_shift(disp[:1], np.array([[0.5, 0.0]])), [[-0.015, 0.0]])
    np.testing.assert_allclose(root_shift(disp, np.zeros((2, 2))), 0.0)


def test_chain_kinematics_matches_full_forward_kinematics():
    walk = make_walk(seconds=1.0, turn_rate=0.4)
    points = foot_point_joints(walk.skeleton)
    assert len(points) >= 2
    fk = ChainKinematics(walk.skeleton, points)
    np.testing.assert_allclose(fk.positions(walk.rotations, walk.translations),
                               walk.world_positions()[:, points], atol=1e-12)


def test_config_is_validated():
    with pytest.raises(ValueError, match="height_fade"):
        FootLockConfig(height_margin=0.05, height_fade=0.02)
    with pytest.raises(ValueError, match="fast_speed"):
        FootLockConfig(slow_speed=2.0, fast_speed=1.0)
    with pytest.raises(ValueError, match="slow_speed"):
        FootLockConfig(slow_speed=float("nan"))
    with pytest.raises(ValueError, match="lock"):
        GeneratorConfig(lock="tight")


def _decode(walk: Motion, raw: np.ndarray, lock: FootLock | None) -> Motion:
    spec = FeatureSpec.fit([raw], walk.skeleton, motion_to_raw(walk)[2], walk.fps)
    dec = BatchPoseDecoder(spec, [RootState(0.0, 0.0, 0.0)], lock=lock)
    rot, trans = zip(*(dec.step_arrays(r[None]) for r in raw))
    return Motion(walk.skeleton, np.concatenate(rot), np.concatenate(trans), walk.fps)


def test_a_gliding_root_is_pulled_back_onto_the_planted_foot():
    walk = make_walk(seconds=4.0, speed=1.2)
    raw, _, _ = motion_to_raw(walk)
    points = foot_point_joints(walk.skeleton)
    planted = planted_heights(walk.world_positions()[:, points, 1])
    glide = raw.copy()
    glide[:, :2] *= 1.5                          # the root travels 50% faster than the legs step

    plain = _decode(walk, raw, None)
    skating = _decode(walk, glide, None)
    locked = _decode(walk, glide, FootLock(walk.skeleton, planted, walk.fps, 1))

    # The procedural walk itself lets its stance foot creep a little; the lock stops that too.
    assert stance_speed(skating) > 0.4 > 0.05 > stance_speed(locked)
    assert stance_speed(locked) < stance_speed(plain)
    slide = [motion_metrics(m.world_positions(), m.skeleton, m.fps).foot_slide_cm_s
             for m in (skating, locked)]
    assert slide[1] < 0.3 * slide[0]
    # Only the root's floor position moved: the joints and the heading are the model's.
    np.testing.assert_array_equal(locked.rotations, skating.rotations)
    diff = locked.translations - skating.translations
    root = walk.skeleton.root_index()
    assert np.abs(np.delete(diff, root, axis=1)).max() == 0.0
    assert np.abs(diff[:, root, 1]).max() == 0.0 and np.abs(diff[:, root]).max() > 0.1


def test_a_forgotten_agent_is_not_locked_on_its_next_frame():
    walk = make_walk(seconds=1.0)
    points = foot_point_joints(walk.skeleton)
    lock = FootLock(walk.skeleton, planted_heights(walk.world_positions()[:, points, 1]),
                    walk.fps, 2)
    r, t = walk.rotations[:2], walk.translations[:2]
    lock.shift(r, t)
    lock.forget(1)
    lock.shift(r[[1, 1]], t[[1, 1]])               # agent 0 "jumps" to frame 1's pose
    assert lock.last_weights[1].sum() == 0.0 and lock.last_weights[0].sum() > 0.0


@pytest.fixture(scope="module")
def shipped() -> Checkpoint:
    return Checkpoint.load(default_checkpoint_path())


def test_the_shipped_walk_keeps_its_stance_foot_planted_with_the_lock_and_glides_without(shipped):
    walks = {}
    for on in (True, False):
        gen = Generator(shipped, rng=1, config=GeneratorConfig(foot_lock=on))
        walks[on] = gen.generate(Descriptor(), 300).slice(60)
    assert stance_speed(walks[False]) > 0.2
    assert stance_speed(walks[True]) < 0.05
    slide = {on: motion_metrics(m.world_positions(), m.skeleton, m.fps).foot_slide_cm_s
             for on, m in walks.items()}
    assert slide[True] < 0.6 * slide[False]
    np.testing.assert_array_equal(walks[True].rotations, walks[False].rotations)


def test_switching_the_lock_on_mid_walk_plants_the_feet_from_then_on(shipped):
    gen = Generator(shipped, rng=1)
    gen.generate(Descriptor(), 60)
    assert not gen.foot_lock
    gliding = gen.generate(Descriptor(), 120)
    gen.set_foot_lock(True)
    planted = gen.generate(Descriptor(), 120)
    assert gen.foot_lock and gen.config.foot_lock
    assert stance_speed(gliding) > 0.2 > 0.05 > stance_speed(planted)
    gen.set_foot_lock(False)
    assert not gen.foot_lock


def _root_acceleration(motion: Motion) -> float:
    """RMS planar acceleration of the body root, m/s^2."""
    r = motion.world_positions()[:, motion.skeleton.root_index()][:, [0, 2]]
    a = np.diff(r, 2, axis=0) * motion.fps ** 2
    return float(np.sqrt((a ** 2).sum(-1).mean()))


def test_smoothing_trades_a_little_glide_for_a_smooth_root(shipped):
    def walk(smoothing):
        config = GeneratorConfig(foot_lock=True, lock=FootLockConfig(smoothing_s=smoothing))
        return Generator(shipped, rng=1, config=config).generate(Descriptor(), 300).slice(60)

    exact, smooth = walk(0.0), walk(0.05)
    assert _root_acceleration(smooth) < 0.6 * _root_acceleration(exact)
    assert stance_speed(exact) < stance_speed(smooth)
    with pytest.raises(ValueError, match="smoothing_s"):
        FootLockConfig(smoothing_s=0.01)
