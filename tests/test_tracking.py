"""Physics tracking: the humanoid follows a kinematic stream frame for frame, the assist keeps it
up and on its feet, falls and blow-ups are counted and recovered from, and modes are pluggable."""
from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest

from physics import metrics
from physics.mjcf import MODELS_DIR, build_humanoid, load_humanoid
from physics.repair import RepairConfig, SwingClearance
from physics.tracking import (CONTROLLERS, EndOfReference, GeneratorReference, Tracker,
                              TrackerConfig, register_controller, track_motion)
from walknet.bvh import Pose, format_bvh, read_bvh
from walknet.synthetic import make_walk


@pytest.fixture(scope="module")
def model():
    shape = make_walk(seconds=4.0, seed=0)
    return load_humanoid(build_humanoid(shape.skeleton, reference=shape))


@pytest.fixture(scope="module")
def walk():
    return make_walk(seconds=3.0, turn_rate=0.3, seed=1)


def contact_metrics(motion):
    return metrics.motion_metrics(motion.world_positions(), motion.skeleton, motion.fps)


def test_each_step_is_one_frame_and_returns_a_pose_on_the_skeleton(model, walk):
    tracker = Tracker(model, walk, TrackerConfig(mode="assist"))
    assert tracker.substeps == 10 and tracker.model.opt.timestep == pytest.approx(1 / 300)
    pose = tracker.step()
    assert isinstance(pose, Pose) and pose.skeleton.names == walk.skeleton.names
    assert tracker.frame == 1 and tracker.time == pytest.approx(1 / 30)
    assert tracker.data.time == pytest.approx(1 / 30)


def test_assist_tracks_a_walk_to_the_end_without_falling(model, walk):
    result = track_motion(model, walk, TrackerConfig(mode="assist"))
    assert result.mode == "assist" and result.falls == 0
    assert result.physics.num_frames == walk.num_frames == result.kinematic.num_frames
    mpjpe = metrics.mpjpe_cm(result.physics.world_positions(), result.placed.world_positions())
    assert mpjpe < 3.0
    share = metrics.assist_share(result.assist_force, model.total_mass)
    assert 0.0 < share < 1.0
    assert contact_metrics(result.physics).penetration_cm < 0.5
    # The simulation writes as BVH like any motion.
    assert format_bvh(result.physics).count("\n") > walk.num_frames


def test_the_assist_can_be_switched_mid_run_without_a_reset(model, walk):
    tracker = Tracker(model, walk, TrackerConfig(mode="assist"))
    for _ in range(10):
        tracker.step()
    assert tracker.assist_forces[-1] > 0.0
    qpos = tracker.data.qpos.copy()
    tracker.set_mode("pd")
    assert tracker.mode == "pd" and tracker.config.mode == "pd"
    np.testing.assert_array_equal(tracker.data.qpos, qpos)     # the state goes on as it was
    tracker.step()
    assert tracker.assist_forces[-1] == 0.0 and tracker.frame == 11 and tracker.falls == 0
    tracker.set_mode("assist")
    for _ in range(5):
        tracker.step()
    assert tracker.assist_forces[-1] > 0.0 and tracker.falls == 0
    with pytest.raises(ValueError, match="new Tracker"):
        tracker.set_mode("balance")


def test_physics_removes_most_of_a_skating_walks_foot_sliding(model):
    skating = make_walk(seconds=3.0, step_amp=1.4, seed=3)  # strides too long: feet slide
    result = track_motion(model, skating, TrackerConfig(mode="assist"))
    kinematic, physical = contact_metrics(result.kinematic), contact_metrics(result.physics)
    assert kinematic.foot_slide_cm_s > 30.0
    assert physical.foot_slide_cm_s < 0.5 * kinematic.foot_slide_cm_s
    assert result.falls == 0


def test_pd_alone_falls_and_each_fall_is_counted_timed_and_recovered(model, walk):
    tracker = Tracker(model, walk, TrackerConfig(mode="pd"))
    result = tracker.run()
    assert result.mode == "pd"
    assert 1 <= result.falls == len(result.fall_times) == len(result.fall_reasons)
    assert set(result.fall_reasons) <= {"path drift", "pose", "low root", "numerics"}
    assert np.all(np.diff(result.fall_times) > 0)
    assert 0.0 < metrics.survival_time(result.fall_times, result.duration_s) < result.duration_s
    # It was put back on the reference and went on to the last frame.
    assert result.physics.num_frames == walk.num_frames
    assert np.all(result.assist_force == 0.0)


def test_a_figure_left_behind_upright_is_a_path_drift_fall(model, walk):
    # From frame 30 the reference walks on 1 m to the side: the figure cannot follow a jump, so
    # it falls by distance, but its pose, moved onto its own floor position, still matches.
    jumped = copy.deepcopy(walk)
    root = jumped.skeleton.root_index()
    jumped.translations[30:, root, 0] += 1.0
    result = track_motion(model, jumped, TrackerConfig(mode="assist"))
    assert result.fall_reasons == ["path drift"] and result.fall_times == [pytest.approx(1.0)]
    # Put back onto the reference at rest, not at the jump's 30 m/s, it walks on from there.
    assert result.physics.num_frames == jumped.num_frames


def test_a_numerical_blow_up_is_caught_like_a_fall(model, walk):
    tracker = Tracker(model, walk, TrackerConfig(mode="assist"))
    for _ in range(5):
        tracker.step()
    tracker.data.qvel[10] = np.nan
    tracker.step()
    assert tracker.falls == 1 and tracker.fall_times == [pytest.approx(6 / 30)]
    assert np.all(np.isfinite(tracker.data.qpos)) and np.all(np.isfinite(tracker.data.qvel))
    tracker.step()
    assert tracker.falls == 1


def test_a_live_stream_is_tracked_in_lockstep(model, walk):
    class Stream:  # anything with .step() -> Pose, like a generator
        skeleton, fps = walk.skeleton, 30.0

        def __init__(self):
            self.pulled = 0

        def step(self):
            self.pulled += 1
            return walk.frame(min(self.pulled - 1, walk.num_frames - 1))

    stream = Stream()
    tracker = Tracker(model, stream, TrackerConfig(mode="assist"))
    assert stream.pulled == 2  # the first frame and the one its velocity needs
    for _ in range(20):
        tracker.step()
    assert stream.pulled == 21 and tracker.frame == 20


def test_generator_reference_passes_the_descriptor_through(walk):
    class FakeGenerator:
        skeleton, fps = walk.skeleton, 30.0

        def __init__(self):
            self.seen = []

        def step(self, descriptor, clamp=False):
            self.seen.append((descriptor, clamp))
            return walk.frame(0)

    gen = FakeGenerator()
    ref = GeneratorReference(gen, "calm", clamp=True)
    ref.step()
    ref.descriptor = "happy"
    ref.step()
    assert gen.seen == [("calm", True), ("happy", True)]


def test_a_finite_reference_ends_with_end_of_reference(model):
    short = make_walk(seconds=0.2, seed=4)
    tracker = Tracker(model, short)
    for _ in range(short.num_frames - 1):
        tracker.step()
    with pytest.raises(EndOfReference):
        tracker.step()


def test_a_120_fps_take_is_resampled_to_the_control_rate(model):
    fast = make_walk(seconds=1.0, fps=120.0, seed=5)
    result = track_motion(model, fast, TrackerConfig(mode="assist"))
    assert result.physics.fps == 30.0 and result.physics.num_frames == 30


def test_another_mode_plugs_in_as_a_controller(model, walk):
    class Limp:
        """Servos off, no torques: the body collapses."""
        name = "limp"

        def __init__(self, tracker):
            tracker.set_servo_gains(0.0)

        def reset(self):
            pass

        def frame(self, q_from, q_to, v_ref):
            pass

        def __call__(self, model, data, q_target, v_target):
            data.qfrc_applied[:] = 0.0

    register_controller("limp", Limp)
    try:
        result = track_motion(model, walk, TrackerConfig(mode="limp"), seconds=2.0)
        assert result.mode == "limp" and result.falls >= 1
    finally:
        CONTROLLERS.pop("limp")


def test_a_bounded_history_tracks_a_live_stream_as_the_full_one_does(model, walk):
    class Stream:
        skeleton, fps = walk.skeleton, 30.0

        def __init__(self):
            self.t = -1

        def step(self):
            self.t = min(self.t + 1, walk.num_frames - 1)
            return walk.frame(self.t)

    # Anchoring on, so the live anchor offsets are read back by frame from the bounded record.
    runs = {}
    for keep in (None, 5):
        cfg = TrackerConfig(mode="assist", anchor_stance=True, history_frames=keep)
        tracker = Tracker(model, Stream(), cfg)
        poses = [tracker.step().translations.copy() for _ in range(60)]
        runs[keep] = tracker, np.array(poses)
    full, bounded = runs[None][0], runs[5][0]
    np.testing.assert_array_equal(runs[None][1], runs[5][1])
    np.testing.assert_array_equal(full.data.qpos, bounded.data.qpos)
    assert len(full.assist_forces) == 60 and full.follow_offsets.shape == (61, 3)
    for record in (bounded.assist_forces, bounded.swing_lifts, bounded._follows,
                   bounded._anchor_offsets):
        assert len(record) < 10 and record.total >= 60
    np.testing.assert_array_equal(bounded.anchor_offsets, full.anchor_offsets[-len(
        bounded.anchor_offsets):])
    with pytest.raises(ValueError, match="history_frames"):
        bounded.run()
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="history_frames"):
            Tracker(model, walk, TrackerConfig(history_frames=bad))


def test_bad_settings_and_references_are_refused(model, walk):
    with pytest.raises(ValueError, match="unknown tracking mode"):
        Tracker(model, walk, TrackerConfig(mode="dance"))
    with pytest.raises(ValueError, match="substeps"):
        Tracker(model, walk, TrackerConfig(substeps=0))
    with pytest.raises(ValueError, match="TrackerConfig.balance must be a BalanceConfig"):
        Tracker(model, walk, TrackerConfig(mode="balance", balance={"control_hz": 50.0}))
    with pytest.raises(ValueError, match="TrackerConfig.repair must be a RepairConfig"):
        Tracker(model, walk, TrackerConfig(repair=0.03))
    with pytest.raises(ValueError, match="at least 2 frames"):
        Tracker(model, walk.slice(0, 1))
    bad = walk.slice(0, 10)
    bad.rotations[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Tracker(model, bad)
    with pytest.raises(TypeError, match="reference"):
        Tracker(model, object())


def test_a_skeleton_mismatch_is_refused(walk):
    bandai = load_humanoid(MODELS_DIR / "bandai.xml")
    with pytest.raises(ValueError, match="other joints|skeleton"):
        moda = load_humanoid(MODELS_DIR / "moda.xml")
        Tracker(moda, walk)
    assert bandai.skeleton.names == walk.skeleton.names  # same names, another body: allowed


def test_a_skeleton_is_built_into_a_model_on_the_fly(walk):
    tracker = Tracker(walk.skeleton, walk, TrackerConfig(mode="assist"))
    assert tracker.model.nbody == 22  # world + 21 bodies (joint_Root is folded into the world)
    tracker.step()


@pytest.mark.corpus
def test_recorded_bandai_walks_track_with_assist(shared_data):
    folder = shared_data / "bandai" / "dataset-2"
    for name in ("dataset-2_walk_normal_001.bvh.gz",
                 "dataset-2_walk-turn-right_feminine_001.bvh.gz"):
        take = read_bvh(folder / name)
        result = track_motion(MODELS_DIR / "bandai.xml", take, TrackerConfig(mode="assist"),
                              seconds=3.0)
        assert result.falls == 0, name
        mpjpe = metrics.mpjpe_cm(result.physics.world_positions(),
                                 result.placed.world_positions())
        assert mpjpe < 5.0, name


def test_a_fast_swing_foot_skimming_the_floor_is_lifted_to_the_clearance(model, walk):
    repair = SwingClearance(model.model, model.layout.sole_geoms,
                            RepairConfig(lift_gain=0.0, min_clearance=0.03))
    tracker = Tracker(model, walk, TrackerConfig(mode="pd", swing_clearance=0.0))
    q0 = tracker._q_ref.copy()
    d = mujoco.MjData(model.model)

    def lowest(q):
        d.qpos[:] = q
        mujoco.mj_kinematics(model.model, d)
        return [min(tracker._corners(d, g)[:, 2].min() for g in geoms)
                for geoms in tracker._foot_groups]

    # Standing still: nothing moves, nothing is lifted.
    same, lift = repair(q0, q0, 30.0)
    assert np.all(lift == 0.0) and np.array_equal(same, q0)
    # The whole body gliding forward at 3 m/s: every foot is fast, and one closer to the floor
    # than 3 cm is lifted to 3 cm with its orientation kept (a foot already higher is not).
    ahead = q0.copy()
    ahead[0] += 0.1
    lifted, lift = repair(q0, ahead, 30.0)
    low = np.array(lowest(ahead))
    assert low.min() < 0.01
    np.testing.assert_allclose(lift, np.clip(0.03 - low, 0.0, None), atol=1e-4)
    after = np.array(lowest(lifted))
    np.testing.assert_allclose(after, np.maximum(low, 0.03), atol=2e-3)
    foot = repair.feet[int(np.argmax(lift))]
    d.qpos[:] = ahead
    mujoco.mj_kinematics(model.model, d)
    before = d.xquat[foot].copy()
    d.qpos[:] = lifted
    mujoco.mj_kinematics(model.model, d)
    assert abs(abs(np.dot(before, d.xquat[foot])) - 1.0) < 1e-4
    np.testing.assert_array_equal(lifted[:7], ahead[:7])   # the root does not move


def test_the_swing_clearance_repair_is_reported_and_can_be_turned_off(model, walk):
    on = track_motion(model, walk, TrackerConfig(mode="assist"))
    off = track_motion(model, walk, TrackerConfig(mode="assist", swing_clearance=0.0))
    assert len(on.swing_lift) == on.physics.num_frames - 1
    assert np.all(off.swing_lift == 0.0) and np.all(on.swing_lift >= 0.0)
    assert np.all(on.swing_lift <= RepairConfig().lift_max + 1e-12)
    # The metrics compare with the reference as given, not as repaired.
    np.testing.assert_allclose(on.placed.world_positions(), off.placed.world_positions())
    with pytest.raises(ValueError, match="swing_clearance"):
        TrackerConfig(swing_clearance=-0.01).validated()


def test_lifting_the_swing_toe_stops_it_striking_the_floor_on_a_recorded_walk(shared_data):
    # Tracked joint by joint without the repair, this walk's swing toe hits the floor once a
    # stride (1,800 N on the toe, the body thrown up, the swing foot 40 cm off its target).
    take = read_bvh(shared_data / "bandai" / "dataset-2" / "dataset-2_walk_normal_001.bvh.gz")
    names = take.skeleton.names
    toes, hips = [names.index("Toes_L"), names.index("Toes_R")], names.index("Hips")
    err = {}
    for clearance in (0.0, 0.032):
        result = track_motion(MODELS_DIR / "bandai.xml", take,
                              TrackerConfig(mode="assist", swing_clearance=clearance))
        err[clearance] = np.linalg.norm(result.physics.world_positions()
                                        - result.placed.world_positions(), axis=-1)
    assert err[0.0][:, toes].max() > 0.3 and err[0.032][:, toes].max() < 0.1
    assert err[0.0][:, hips].max() > 0.05 and err[0.032][:, hips].max() < 0.03
    # A lifted foot bends its knee (compared with the reference as given), yet the mean error
    # over all joints falls.
    assert err[0.032].mean() < 0.6 * err[0.0].mean()


def test_the_model_copy_is_the_trackers_own(model, walk):
    before = model.model.actuator_gainprm[:, 0].copy()
    tracker = Tracker(model, walk, TrackerConfig(mode="assist", gain_scale=2.0))
    assert np.allclose(model.model.actuator_gainprm[:, 0], before)
    assert tracker.model.actuator_gainprm[0, 0] == pytest.approx(2.0 * before[0])
    assert isinstance(tracker.data, mujoco.MjData)
