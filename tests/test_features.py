"""Per-frame features: root velocity in the heading frame, continuous exponential maps, constant
columns removed, normalisation, and the exact inverse back to a Motion and a BVH file."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from walknet.bvh import Motion, Skeleton, read_bvh, write_bvh
from walknet.features import (ROOT_COLUMNS, FeatureSpec, PoseDecoder, RootState,
                              continuous_expmap, motion_to_raw, raw_columns, raw_to_motion,
                              root_trajectory, worst_roundtrip_mm)
from walknet.synthetic import make_walk, reframe_joint, synthetic_skeleton

BANDAI_TAKES = [
    "dataset-2/dataset-2_walk_normal_001.bvh.gz",
    "dataset-2/dataset-2_walk-turn-left_feminine_023.bvh.gz",
    "dataset-2/dataset-2_run_active_001.bvh.gz",
    "dataset-1/dataset-1_walk_normal_002.bvh.gz",  # its joint_Root carrier moves
]


def col(columns, name):
    return columns.index(name)


def body_positions(m: Motion) -> np.ndarray:
    """World positions of the joints below the carrier (every joint but joint_Root)."""
    keep = [j for j, n in enumerate(m.skeleton.names) if n != "joint_Root"]
    return m.world_positions()[:, keep]


def turn_world(m: Motion, angle: float, shift=(0.0, 0.0, 0.0)) -> Motion:
    """The same take turned about the up axis by ``angle`` and moved by ``shift`` (world)."""
    hips = m.skeleton.index("Hips")
    q = Rotation.from_euler("y", angle)
    rots, trans = m.rotations.copy(), m.translations.copy()
    rots[:, hips] = (q * Rotation.from_quat(rots[:, hips])).as_quat()
    trans[:, hips] = q.apply(trans[:, hips]) + np.asarray(shift)
    return Motion(m.skeleton, rots, trans, m.fps, m.source)


def move_carrier(m: Motion) -> Motion:
    """The same body motion with joint_Root wandering and turning, Hips compensating."""
    root, hips = m.skeleton.index("joint_Root"), m.skeleton.index("Hips")
    T = m.num_frames
    t = np.arange(T) / m.fps
    carrier_rot = Rotation.from_euler("y", 0.3 * np.sin(t)[:, None])
    carrier_pos = np.stack([0.5 * t, 0.02 * np.sin(3 * t), -0.2 * t], -1)
    rots, trans = m.rotations.copy(), m.translations.copy()
    rots[:, root], trans[:, root] = carrier_rot.as_quat(), carrier_pos
    world_rot = Rotation.from_quat(m.rotations[:, hips])
    rots[:, hips] = (carrier_rot.inv() * world_rot).as_quat()
    trans[:, hips] = carrier_rot.inv().apply(m.translations[:, hips] - carrier_pos)
    return Motion(m.skeleton, rots, trans, m.fps, m.source)


# --------------------------------------------------------------------------------------------
# Layout and meaning of the columns


def test_columns_are_root_then_rotations_then_translations_without_the_carrier():
    sk = synthetic_skeleton()
    cols = raw_columns(sk)
    assert cols[:7] == ROOT_COLUMNS
    # 20 body joints below Hips, each with rotation channels only
    assert len(cols) == 7 + 3 * 20
    assert not any(c.startswith(("joint_Root.", "Hips.")) for c in cols)
    assert cols[7:10] == ["Spine.rot_x", "Spine.rot_y", "Spine.rot_z"]
    raw, start, columns = motion_to_raw(make_walk(seconds=1.0))
    assert columns == cols and raw.shape == (30, len(cols))
    assert isinstance(start, RootState)


def test_straight_walk_moves_forward_in_the_heading_frame():
    m = make_walk(seconds=4.0, speed=1.2)
    raw, start, cols = motion_to_raw(m)
    assert raw[:, col(cols, "root.vel_z")].mean() == pytest.approx(1.2, rel=0.03)
    assert abs(raw[:, col(cols, "root.vel_x")].mean()) < 0.02
    heading = np.cumsum(raw[:, col(cols, "root.yaw_rate")]) / 30.0
    assert np.ptp(heading) < 0.3  # the pelvis sways but the walk does not turn
    hips_y = m.world_positions()[:, m.skeleton.index("Hips"), 1]
    assert np.allclose(raw[:, col(cols, "root.height")], hips_y)
    assert (start.x, start.z) == pytest.approx(tuple(m.world_positions()[0, 1, [0, 2]]))


@pytest.mark.parametrize("turn_rate", [0.6, -0.6])
def test_yaw_rate_is_about_the_up_axis_so_a_right_turn_is_negative(turn_rate):
    raw, _, cols = motion_to_raw(make_walk(seconds=4.0, turn_rate=turn_rate))
    heading = np.cumsum(raw[:, col(cols, "root.yaw_rate")]) / 30.0
    rate = np.polyfit(np.arange(len(raw)) / 30.0, heading, 1)[0]  # over the pelvis sway
    assert rate == pytest.approx(-turn_rate, abs=0.05)
    assert raw[:, col(cols, "root.vel_z")].mean() == pytest.approx(1.2, rel=0.05)


def test_features_do_not_depend_on_where_the_take_is_or_which_way_it_faces():
    m = make_walk(seconds=2.0, turn_rate=0.3)
    raw, start, _ = motion_to_raw(m)
    raw2, start2, _ = motion_to_raw(turn_world(m, 2.5, shift=(3.0, 0.0, -1.0)))
    assert np.abs(raw2 - raw).max() < 1e-9
    assert start2.yaw == pytest.approx(start.yaw + 2.5)
    assert (start2.x, start2.z) != pytest.approx((start.x, start.z))


def test_heading_does_not_depend_on_the_root_joints_local_axes():
    # Bandai's Hips axes are turned ~90 degrees about Z; the heading must not notice.
    m = make_walk(seconds=2.0, turn_rate=-0.4)
    turned = reframe_joint(m, "Hips", Rotation.from_euler("zx", [90, 20], degrees=True))
    raw, start, cols = motion_to_raw(m)
    raw2, start2, _ = motion_to_raw(turned)
    for name in ("root.vel_x", "root.vel_z", "root.height", "root.yaw_rate"):
        assert np.allclose(raw2[:, col(cols, name)], raw[:, col(cols, name)], atol=1e-9), name
    assert (start2.x, start2.z, start2.yaw) == pytest.approx((start.x, start.z, start.yaw))
    _, yaw = root_trajectory(turned)
    assert np.allclose(yaw, root_trajectory(m)[1])


def test_root_trajectory_is_the_hips_floor_path_at_the_motions_own_rate():
    m = make_walk(seconds=3.0, fps=60.0, turn_rate=0.5)
    xz, yaw = root_trajectory(m)
    assert xz.shape == (180, 2) and yaw.shape == (180,)
    pos = m.world_positions()
    assert np.allclose(xz, pos[:, m.skeleton.index("Hips")][:, [0, 2]])
    # the heading is the horizontal perpendicular to the left-to-right hip line
    lr = pos[:, m.skeleton.index("UpperLeg_R")] - pos[:, m.skeleton.index("UpperLeg_L")]
    forward = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], -1)
    assert np.allclose(np.sum(forward * lr, -1), 0.0, atol=1e-12)
    assert np.all(np.cross(lr, forward)[:, 1] > 0)  # right-to-left x forward is up: not backwards
    assert np.abs(np.diff(yaw)).max() < 0.1  # unwrapped
    heading_speed = np.polyfit(np.arange(180) / 60.0, yaw, 1)[0]
    assert heading_speed == pytest.approx(-0.5, abs=0.05)


def test_resamples_to_30_fps():
    m = make_walk(seconds=2.0, fps=120.0)
    raw, _, _ = motion_to_raw(m)
    assert raw.shape[0] == 60
    assert np.allclose(raw[:, 2], motion_to_raw(m.resample(30.0))[0][:, 2])


# --------------------------------------------------------------------------------------------
# Exponential maps


def test_exponential_maps_stay_continuous_through_pi():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    angles = np.linspace(0.7 * np.pi, 1.4 * np.pi, 80)
    quats = Rotation.from_rotvec(angles[:, None] * axis).as_quat()[:, None]
    naive = Rotation.from_quat(quats[:, 0]).as_rotvec()
    assert np.linalg.norm(np.diff(naive, axis=0), axis=-1).max() > 5.0  # scipy flips at pi
    v = continuous_expmap(quats)[:, 0]
    step = np.linalg.norm(np.diff(v, axis=0), axis=-1)
    assert step.max() < 2 * (angles[1] - angles[0])
    assert np.allclose(v, angles[:, None] * axis)  # it follows the same path, beyond pi
    same = Rotation.from_rotvec(v) * Rotation.from_quat(quats[:, 0]).inv()
    assert np.allclose(same.magnitude(), 0.0, atol=1e-9)


def test_a_joint_turning_through_pi_gives_continuous_columns_and_round_trips():
    m = make_walk(seconds=2.0)
    j = m.skeleton.index("LowerArm_L")
    angles = np.linspace(0.5 * np.pi, 1.5 * np.pi, m.num_frames)
    m.rotations[:, j] = Rotation.from_euler("z", angles[:, None]).as_quat()
    raw, start, cols = motion_to_raw(m)
    e = raw[:, col(cols, "LowerArm_L.rot_x"):col(cols, "LowerArm_L.rot_z") + 1]
    assert np.linalg.norm(np.diff(e, axis=0), axis=-1).max() < 0.1
    assert np.abs(np.linalg.norm(e, axis=-1) - angles).max() < 1e-9
    assert worst_roundtrip_mm(m)[1] < 1e-3


# --------------------------------------------------------------------------------------------
# The inverse


@pytest.mark.parametrize("kw", [dict(), dict(turn_rate=0.8, speed=1.0), dict(speed=2.5),
                                dict(fps=120.0, turn_rate=-0.5), dict(fps=25.0)])
def test_raw_to_motion_is_the_exact_inverse(kw):
    m = make_walk(seconds=3.0, **kw)
    raw, start, _ = motion_to_raw(m)
    back = raw_to_motion(raw, m.skeleton, start, 30.0)
    assert back.fps == 30.0
    ref = m.resample(30.0)
    assert back.num_frames == ref.num_frames
    assert np.abs(body_positions(back) - body_positions(ref)).max() < 1e-9
    frames, worst = worst_roundtrip_mm(m)
    assert frames == ref.num_frames and worst < 1e-3


def test_the_root_path_is_integrated_from_velocities():
    m = make_walk(seconds=2.0, turn_rate=0.4)
    raw, start, cols = motion_to_raw(m)
    ref = body_positions(raw_to_motion(raw, m.skeleton, start, 30.0))
    # another start state turns and moves the whole path rigidly about the first root position
    moved = body_positions(raw_to_motion(
        raw, m.skeleton, RootState(start.x + 1, start.z - 2, start.yaw + 0.5), 30.0))
    pivot = np.array([start.x, 0.0, start.z])
    expect = Rotation.from_euler("y", 0.5).apply((ref - pivot).reshape(-1, 3)).reshape(ref.shape)
    assert np.abs(moved - (expect + pivot + [1, 0, -2])).max() < 1e-9
    # a faster frame 10 displaces every later frame, not the earlier ones
    faster = raw.copy()
    faster[10, col(cols, "root.vel_z")] += 3.0  # 0.1 m further in one frame
    pos = body_positions(raw_to_motion(faster, m.skeleton, start, 30.0))
    shift = np.linalg.norm(pos - ref, axis=-1)
    assert np.allclose(shift[:10], 0.0) and np.allclose(shift[10:], 0.1)


def test_the_first_frames_velocity_repeats_the_second_and_is_not_integrated():
    raw, start, cols = motion_to_raw(make_walk(seconds=1.0, turn_rate=0.5))
    assert np.array_equal(raw[0, [0, 1, 3]], raw[1, [0, 1, 3]])
    m = raw_to_motion(raw, synthetic_skeleton(), start, 30.0)
    hips = m.world_positions()[0, m.skeleton.index("Hips")]
    assert (hips[0], hips[2]) == pytest.approx((start.x, start.z))


def test_a_moving_carrier_is_folded_into_the_root():
    m = move_carrier(make_walk(seconds=2.0, turn_rate=0.3))
    raw, start, _ = motion_to_raw(m)
    back = raw_to_motion(raw, m.skeleton, start, 30.0)
    assert np.abs(body_positions(back) - body_positions(m)).max() < 1e-9
    carrier = m.skeleton.index("joint_Root")
    assert np.allclose(back.translations[:, carrier], 0.0)
    assert np.allclose(back.rotations[:, carrier], [0, 0, 0, 1])
    assert worst_roundtrip_mm(m)[1] < 1e-3


def test_the_inverse_writes_a_bvh_that_reopens(tmp_path):
    m = make_walk(seconds=2.0, turn_rate=-0.7)
    raw, start, _ = motion_to_raw(m)
    path = tmp_path / "back.bvh.gz"
    write_bvh(path, raw_to_motion(raw, m.skeleton, start, 30.0))
    again = read_bvh(path)
    assert again.skeleton.names == m.skeleton.names
    assert np.abs(body_positions(again) - body_positions(m)).max() < 1e-6


def test_pose_decoder_steps_reproduce_raw_to_motion():
    m = make_walk(seconds=2.0, turn_rate=0.5)
    raw, start, cols = motion_to_raw(m)
    spec = FeatureSpec.fit([raw], m.skeleton, cols, 30.0)
    dec = PoseDecoder(spec, start)
    assert dec.state == start
    poses = [dec.step(r) for r in raw]
    stepped = Motion.from_poses(poses, 30.0)
    whole = raw_to_motion(raw, m.skeleton, start, 30.0)
    assert np.abs(stepped.world_positions() - whole.world_positions()).max() < 1e-9
    end = whole.world_positions()[-1, m.skeleton.index("Hips")]
    assert (dec.state.x, dec.state.z) == pytest.approx((end[0], end[2]))
    with pytest.raises(ValueError, match="columns"):
        dec.step(raw[0, :-1])


# --------------------------------------------------------------------------------------------
# Normalisation


def fitted(**kw):
    raws, start, cols = [], None, None
    for seed, turn in ((0, 0.0), (1, 0.5), (2, -0.4)):
        raw, start, cols = motion_to_raw(make_walk(seconds=2.0, turn_rate=turn, seed=seed))
        raws.append(raw)
    return raws, cols, FeatureSpec.fit(raws, synthetic_skeleton(), cols, 30.0, **kw)


def test_feature_spec_drops_constant_columns_and_normalises_the_rest():
    raws, cols, spec = fitted()
    # the toes, neck and shoulders never move in the synthetic walk
    for name in ("Toes_L.rot_x", "Neck.rot_y", "Shoulder_R.rot_z"):
        assert not spec.keep[col(cols, name)]
    assert spec.keep[col(cols, "root.vel_z")] and spec.keep[col(cols, "UpperLeg_L.rot_x")]
    assert spec.num_features == spec.keep.sum() == len(spec.kept_columns) < len(cols)
    x = spec.encode(np.concatenate(raws))
    assert x.shape[1] == spec.num_features
    assert np.allclose(x.mean(0), 0.0, atol=1e-9) and np.allclose(x.std(0), 1.0)


def test_columns_that_barely_move_are_fixed_at_their_mean_but_root_rates_are_kept():
    raws, cols, _ = fitted()
    jitter, steady = col(cols, "Toes_L.rot_x"), col(cols, "root.vel_x")
    rng = np.random.default_rng(0)
    raws = [r.copy() for r in raws]
    for r in raws:
        r[:, jitter] += 1e-3 * rng.standard_normal(len(r))   # 0.06 degrees: no visible motion
        r[:, steady] = 0.3 + 1e-4 * rng.standard_normal(len(r))  # a steady but real sidestep
    spec = FeatureSpec.fit(raws, synthetic_skeleton(), cols, 30.0)
    assert not spec.keep[jitter] and spec.keep[steady]
    back = spec.decode(spec.encode(raws[0]))
    assert np.ptp(back[:, jitter]) < 1e-9                      # written back as one value
    assert np.abs(back[:, jitter] - raws[0][:, jitter]).max() < 6e-3  # within the jitter
    assert np.abs(back[:, steady] - raws[0][:, steady]).max() < 1e-9
    assert FeatureSpec.fit(raws, synthetic_skeleton(), cols, 30.0, tol=1e-6).keep[jitter]


def test_decode_inverts_encode_including_removed_columns():
    raws, cols, spec = fitted()
    assert np.abs(spec.decode(spec.encode(raws[1])) - raws[1]).max() < 1e-9
    one = spec.encode(raws[0][5])  # single frames work too
    assert one.shape == (spec.num_features,)
    assert np.allclose(spec.decode(one), raws[0][5])


def test_feature_spec_survives_json():
    raws, cols, spec = fitted()
    again = FeatureSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again.columns == spec.columns and again.fps == spec.fps
    assert again.skeleton.fingerprint() == spec.skeleton.fingerprint()
    assert np.array_equal(again.encode(raws[2]), spec.encode(raws[2]))


def near_pi_takes():
    """Three walks whose left elbow swings about 180 degrees, starting on either side of pi, so
    their continuous exponential maps take different branches."""
    raws, cols = [], None
    for seed, phase in ((0, 0.0), (1, np.pi), (2, 0.5 * np.pi)):
        m = make_walk(seconds=2.0, seed=seed)
        j = m.skeleton.index("LowerArm_L")
        t = np.arange(m.num_frames) / m.fps
        m.rotations[:, j] = Rotation.from_euler("z", (np.pi + 0.3 * np.sin(6 * t + phase))[:, None]).as_quat()
        raw, _, cols = motion_to_raw(m)
        raws.append(raw)
    return raws, cols


def test_rotations_are_modelled_relative_to_their_mean_so_a_joint_near_pi_is_unimodal():
    raws, cols = near_pi_takes()
    z = col(cols, "LowerArm_L.rot_z")
    absolute = np.concatenate(raws)[:, z]
    assert absolute.min() < -2.5 and absolute.max() > 2.5  # both branches of pi
    spec = FeatureSpec.fit(raws, synthetic_skeleton(), cols, 30.0)
    rel = np.concatenate([spec.relative(r) for r in raws])[:, z]
    assert np.abs(rel).max() < 0.31 and rel.std() < 0.25
    # decode gives back the same rotations (scipy's branch, not the take's)
    back = spec.decode(spec.encode(raws[1]))
    for g in (z - 2, col(cols, "UpperLeg_R.rot_x"), col(cols, "root.rot_x")):
        diff = Rotation.from_rotvec(back[:, g:g + 3]).inv() * Rotation.from_rotvec(raws[1][:, g:g + 3])
        assert diff.magnitude().max() < 1e-9
    other = [i for i, c in enumerate(cols) if ".rot_" not in c]
    assert np.abs(back[:, other] - raws[1][:, other]).max() < 1e-9


def test_composing_with_the_reference_agrees_with_scipy_including_tiny_and_near_pi_angles():
    from walknet.features import compose_rotations

    rng = np.random.default_rng(0)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 300), [0.0, 1e-9, 1e-5, 1e-3],
                             np.pi - np.array([1e-9, 1e-6, 1e-3]), rng.uniform(np.pi, 4, 93)])
    raw = np.concatenate([(angles[:, None] * axes).reshape(200, 6), rng.normal(size=(200, 1))], 1)
    ref = Rotation.random(2, random_state=1).as_quat()
    groups = np.array([0, 3])
    for inverse in (True, False):
        got = compose_rotations(raw, groups, ref, inverse)
        assert np.array_equal(got[:, 6], raw[:, 6])
        for k, g in enumerate(groups):
            r = Rotation.from_quat(ref[k])
            want = (r.inv() if inverse else r) * Rotation.from_rotvec(raw[:, g:g + 3])
            assert np.all(np.linalg.norm(got[:, g:g + 3], axis=1) <= np.pi + 1e-12)
            err = (Rotation.from_rotvec(got[:, g:g + 3]) * want.inv()).magnitude()
            assert err.max() < 1e-9
    assert np.abs(compose_rotations(compose_rotations(raw, groups, ref, True), groups, ref, False)
                  [:, :6] - Rotation.from_rotvec(raw[:, :6].reshape(-1, 3)).as_rotvec()
                  .reshape(200, 6)).max() < 1e-9


def test_absolute_specs_and_their_fingerprints_stay_apart():
    from walknet.checkpoint import feature_fingerprint

    raws, cols = near_pi_takes()
    plain = FeatureSpec.fit(raws, synthetic_skeleton(), cols, 30.0, relative=False)
    assert plain.reference is None and "reference" not in plain.to_dict()
    assert np.allclose(plain.encode(raws[0]), (raws[0][:, plain.keep] - plain.mean) / plain.std)
    rel = FeatureSpec.fit(raws, synthetic_skeleton(), cols, 30.0)
    again = FeatureSpec.from_dict(json.loads(json.dumps(rel.to_dict())))
    assert np.array_equal(again.encode(raws[2]), rel.encode(raws[2]))
    assert feature_fingerprint(again) == feature_fingerprint(rel) != feature_fingerprint(plain)
    with pytest.raises(ValueError, match="reference"):
        FeatureSpec(rel.skeleton, rel.fps, rel.columns, rel.keep, rel.fill, rel.mean, rel.std,
                    rel.reference[:-1])


def test_feature_spec_refuses_bad_input():
    raws, cols, spec = fitted()
    with pytest.raises(ValueError, match="columns"):
        spec.encode(raws[0][:, :-1])
    with pytest.raises(ValueError, match="NaN"):
        spec.encode(np.where(np.arange(len(cols)) == 3, np.nan, raws[0]))
    with pytest.raises(ValueError, match="features"):
        spec.decode(np.zeros((4, spec.num_features + 1)))
    with pytest.raises(ValueError, match="NaN"):
        spec.decode(np.full((2, spec.num_features), np.nan))
    with pytest.raises(ValueError, match="at least one"):
        FeatureSpec.fit([], synthetic_skeleton(), cols, 30.0)
    with pytest.raises(ValueError, match="widths"):
        FeatureSpec.fit([raws[0][:, :-2]], synthetic_skeleton(), cols, 30.0)
    with pytest.raises(ValueError, match="missing"):
        FeatureSpec.from_dict({k: v for k, v in spec.to_dict().items() if k != "std"})


# --------------------------------------------------------------------------------------------
# Bad input to the conversions


def test_conversions_refuse_bad_input():
    m = make_walk(seconds=1.0)
    raw, start, _ = motion_to_raw(m)
    with pytest.raises(ValueError, match=r"\(T, 67\)"):
        raw_to_motion(raw[:, :-1], m.skeleton, start, 30.0)
    bad = raw.copy()
    bad[4, 9] = np.inf
    with pytest.raises(ValueError, match="frame 4, column 9"):
        raw_to_motion(bad, m.skeleton, start, 30.0)
    nan = Motion(m.skeleton, m.rotations.copy(), m.translations.copy(), 30.0)
    nan.translations[3, 1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        motion_to_raw(nan)
    zup = Skeleton.from_dict({**m.skeleton.to_dict(), "up_axis": "z"})
    with pytest.raises(ValueError, match="Y-up"):
        motion_to_raw(Motion(zup, m.rotations, m.translations, 30.0))
    d = m.skeleton.to_dict()
    d["names"] = [n.replace("_L", "_A").replace("_R", "_B") for n in d["names"]]
    with pytest.raises(ValueError, match="left hip"):
        motion_to_raw(Motion(Skeleton.from_dict(d), m.rotations, m.translations, 30.0))


# --------------------------------------------------------------------------------------------
# The real corpus


def test_moda_take_round_trips_within_a_millimetre(shared_data, tmp_path):
    m = read_bvh(shared_data / "moda" / "AV_8Walk_Meredith_HVHA_Rep1.bvh")
    assert m.fps == pytest.approx(120.0, rel=1e-3)  # "Frame Time: 0.008333"
    frames, worst = worst_roundtrip_mm(m)
    assert frames == 266 and worst < 1.0
    raw, start, cols = motion_to_raw(m)
    assert np.median(raw[:, col(cols, "root.vel_z")]) > 0.5  # the heading faces the walk
    path = tmp_path / "moda_back.bvh"
    write_bvh(path, raw_to_motion(raw, m.skeleton, start, 30.0))
    again = read_bvh(path)
    err = np.linalg.norm(again.world_positions() - m.resample(30.0).world_positions(), axis=-1)
    assert err.max() < 1e-3


@pytest.mark.parametrize("take", BANDAI_TAKES)
def test_bandai_takes_round_trip_within_a_millimetre(shared_data, tmp_path, take):
    m = read_bvh(shared_data / "bandai" / take)
    frames, worst = worst_roundtrip_mm(m)
    assert frames == m.num_frames and worst < 1.0
    raw, start, cols = motion_to_raw(m)
    path = tmp_path / "back.bvh.gz"
    write_bvh(path, raw_to_motion(raw, m.skeleton, start, 30.0))
    again = read_bvh(path)
    assert np.abs(body_positions(again) - body_positions(m)).max() < 1e-3
    # Bandai repeats offsets in position channels: constant, so the spec drops them
    spec = FeatureSpec.fit([raw], m.skeleton, cols, 30.0)
    assert not any(spec.keep[i] for i, c in enumerate(cols) if c.endswith(".pos_y"))


def test_bandai_heading_faces_the_direction_of_travel(shared_data):
    files = sorted((shared_data / "bandai").glob("dataset-*/*.bvh.gz"))[::25]
    assert len(files) > 30
    for f in files:
        raw, _, cols = motion_to_raw(read_bvh(f))
        forward = raw[:, col(cols, "root.vel_z")]
        assert np.median(forward) > 0.3 and np.mean(forward > 0) > 0.9, f.name


def test_the_decoders_written_out_yaw_products_equal_scipys():
    from walknet.features import _turn_floor_vector, _yaw_times, yaw_rotation

    rng = np.random.default_rng(3)
    yaw = rng.uniform(-7, 7, 50)
    q = Rotation.random(50, random_state=4).as_quat()
    np.testing.assert_allclose(_yaw_times(yaw, q),
                               (yaw_rotation(yaw) * Rotation.from_quat(q)).as_quat(), atol=1e-12)
    xz = rng.normal(size=(50, 2))
    turned = yaw_rotation(yaw).apply(np.stack([xz[:, 0], np.zeros(50), xz[:, 1]], -1))
    np.testing.assert_allclose(_turn_floor_vector(xz, yaw), turned[:, [0, 2]], atol=1e-12)
