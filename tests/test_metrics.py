"""Foot contact and tracking metrics: known answers on constructed point tracks, then recorded
mocap as the sanity check (it must come out barely sliding)."""
from __future__ import annotations

import logging
import math
import random
from collections import defaultdict

import numpy as np
import pytest

from physics.metrics import (
    assist_share, end_site_joints, estimate_floor, falls_per_minute, foot_points,
    motion_metrics, mpjpe_cm, planar_speeds, root_relative_mpjpe_cm, survival_time, window_frames,
    world_points,
)
from walknet.bvh import Skeleton, read_bvh
from walknet.synthetic import make_walk, synthetic_skeleton

FPS = 30.0


def tiny_skeleton(names=("Foot_L", "Toes_L", "Foot_R", "Toes_R")) -> Skeleton:
    """Hips with two legs of ankle > toe, named as given (left ankle, left toe, right...)."""
    la, lt, ra, rt = names
    joints = [("Hips", -1), ("Knee_L", 0), (la, 1), (lt, 2), ("Knee_R", 0), (ra, 4), (rt, 5)]
    return Skeleton([n for n, _ in joints], np.array([p for _, p in joints]),
                    np.full((7, 3), 0.1), [()] * 7)


def tracks(T: int, left, right) -> np.ndarray:
    """(T, 7, 3) positions for :func:`tiny_skeleton` where every point of the left foot follows
    ``left(t) -> (T, 3)`` and every point of the right foot ``right(t)`` (toe 10 cm ahead)."""
    t = np.arange(T) / FPS
    p = np.zeros((T, 7, 3))
    p[:, 0] = [0.0, 1.0, 0.0]
    p[:, 1] = [0.1, 0.5, 0.0]
    p[:, 4] = [-0.1, 0.5, 0.0]
    p[:, 2], p[:, 5] = left(t), right(t)
    p[:, 3], p[:, 6] = p[:, 2] + [0, 0, 0.1], p[:, 5] + [0, 0, 0.1]
    return p


def still(x=0.0, y=0.0):
    return lambda t: np.tile([x, y, 0.0], (len(t), 1))


def sliding(speed, y=0.0, x=0.0):
    return lambda t: np.stack([np.full_like(t, x), np.full_like(t, y), speed * t], axis=1)


SK = tiny_skeleton()


# ---------------------------------------------------------------------------------------------
# Finding the feet


@pytest.mark.parametrize("names, left", [
    (("Foot_L", "Toes_L", "Foot_R", "Toes_R"), "Foot_L"),                  # Bandai
    (("LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase"), "LeftFoot"),  # MoDa
    (("L_Ankle", "L_Foot", "R_Ankle", "R_Foot"), "L_Ankle"),               # SMPL: foot = toe
    (("mixamorig:LeftFoot", "mixamorig:LeftToeBase", "mixamorig:RightFoot",
      "mixamorig:RightToeBase"), "mixamorig:LeftFoot"),
    (("lFoot", "lToe", "rFoot", "rToe"), "lFoot"),
])
def test_feet_are_found_by_name_with_the_ankle_first_and_the_toes_below_it(names, left):
    sk = tiny_skeleton(names)
    feet = foot_points(sk)
    assert feet == {"left": [2, 3], "right": [5, 6]}
    assert sk.names[feet["left"][0]] == left


def test_the_synthetic_and_real_layouts_put_toe_tips_after_the_joints():
    sk = synthetic_skeleton()
    J = sk.num_joints
    ends = end_site_joints(sk)
    feet = foot_points(sk, end_sites=True)
    left_tip = J + ends.index(sk.index("Toes_L"))
    assert feet["left"] == [sk.index("Foot_L"), sk.index("Toes_L"), left_tip]
    assert foot_points(sk)["left"] == [sk.index("Foot_L"), sk.index("Toes_L")]
    m = make_walk(seconds=0.5)
    pts = world_points(m)
    assert pts.shape == (m.num_frames, J + len(ends), 3)
    np.testing.assert_allclose(pts[:, left_tip], m.world_end_sites()[sk.index("Toes_L")])


def test_zero_length_end_sites_are_not_extra_points():
    sk = tiny_skeleton()
    sk.end_sites = {3: np.zeros(3), 6: np.array([0.0, 0.0, 0.05])}
    assert end_site_joints(sk) == [6]
    assert foot_points(sk, end_sites=True) == {"left": [2, 3], "right": [5, 6, 7]}


def test_a_skeleton_without_recognisable_feet_is_refused_naming_its_joints():
    sk = tiny_skeleton(("Paw_L", "Claw_L", "Paw_R", "Claw_R"))
    with pytest.raises(ValueError, match=r"left foot.*Paw_L"):
        foot_points(sk)
    one_sided = tiny_skeleton(("Foot_L", "Toes_L", "Paw_R", "Claw_R"))
    with pytest.raises(ValueError, match="right foot"):
        foot_points(one_sided)


# ---------------------------------------------------------------------------------------------
# Foot contact metrics with known answers


def test_planted_feet_do_not_slide():
    m = motion_metrics(tracks(30, still(0.1, 0.02), still(-0.1, 0.02)), SK, FPS)
    assert m.foot_slide_cm_s == 0.0
    assert m.skate_ratio == 0.0
    assert m.contact_fraction == 1.0
    assert m.penetration_cm == 0.0 and m.penetration_max_cm == 0.0
    assert m.floating_cm == pytest.approx(2.0)


def test_feet_sliding_on_the_floor_at_1_m_s_slide_at_100_cm_s_and_skate_every_frame():
    m = motion_metrics(tracks(30, sliding(1.0), sliding(1.0, x=-0.2)), SK, FPS)
    assert m.foot_slide_cm_s == pytest.approx(100.0)
    assert m.skate_ratio == 1.0
    assert m.contact_fraction == 1.0


def test_one_skating_foot_is_enough_for_a_skating_frame_and_the_slide_averages_the_points():
    m = motion_metrics(tracks(30, sliding(1.0), still(-0.1)), SK, FPS)
    assert m.skate_ratio == 1.0
    assert m.foot_slide_cm_s == pytest.approx(50.0)


def test_sliding_slower_than_the_skate_speed_is_sliding_but_not_skating():
    m = motion_metrics(tracks(30, sliding(0.4), sliding(0.4, x=-0.2)), SK, FPS)
    assert m.foot_slide_cm_s == pytest.approx(40.0)
    assert m.skate_ratio == 0.0
    faster = motion_metrics(tracks(30, sliding(0.4), sliding(0.4, x=-0.2)), SK, FPS,
                            skate_speed=0.3)
    assert faster.skate_ratio == 1.0


def test_a_one_frame_jump_is_not_skating_because_the_windowed_speed_stays_low():
    p = tracks(30, still(0.1), still(-0.1))
    p[15:, 2:4, 2] += 0.03        # the left foot jumps 3 cm once: 0.9 m/s for one frame pair
    m = motion_metrics(p, SK, FPS)
    assert m.skate_ratio == 0.0
    assert m.foot_slide_cm_s == pytest.approx(0.9 * 100 * 2 / (4 * 29))
    assert window_frames(FPS, 0.25) == 9 and window_frames(20.0, 0.25) == 5


def test_feet_10_cm_up_are_not_in_contact_and_the_sliding_speed_is_undefined(caplog):
    with caplog.at_level(logging.WARNING, logger="physics.metrics"):
        m = motion_metrics(tracks(30, sliding(1.0, y=0.1), still(-0.1, 0.1)), SK, FPS)
    assert m.contact_fraction == 0.0
    assert m.skate_ratio == 0.0
    assert math.isnan(m.foot_slide_cm_s)
    assert m.to_dict()["foot_slide_cm_s"] is None
    assert m.floating_cm == pytest.approx(10.0)
    assert "no foot point" in caplog.text


def test_contact_needs_two_consecutive_frames_below_the_threshold():
    p = tracks(30, still(0.1, 0.2), still(-0.1, 0.2))
    p[10, 2:4, 1] = 0.0           # the left foot dips for a single frame
    assert motion_metrics(p, SK, FPS).contact_fraction == 0.0
    p[11, 2:4, 1] = 0.0           # and for two
    assert motion_metrics(p, SK, FPS).contact_fraction == pytest.approx(1 / (2 * 29))


def test_a_point_2_cm_below_the_floor_penetrates_2_cm_and_does_not_float():
    p = tracks(20, still(0.1, 0.0), still(-0.1, 0.05))
    p[:, 3, 1] = -0.02            # the left toe is sunk in the floor
    p[5, 3, 1] = -0.05            # deepest once
    m = motion_metrics(p, SK, FPS)
    assert m.penetration_max_cm == pytest.approx(5.0)
    assert m.penetration_cm == pytest.approx((19 * 2 + 5) / 20)
    assert m.floating_cm == 0.0


def test_the_floor_height_and_the_up_axis_only_move_the_origin():
    p = tracks(30, sliding(0.7), still(-0.1, 0.03))
    ref = motion_metrics(p, SK, FPS).to_dict()
    raised = p + [0.0, 0.4, 0.0]
    lifted = motion_metrics(raised, SK, FPS, floor=0.4).to_dict()
    z_up = motion_metrics(p[..., [0, 2, 1]], SK, FPS, up_axis="z").to_dict()
    for d in (lifted, z_up):
        d.pop("floor_m")
        assert d == pytest.approx({k: v for k, v in ref.items() if k != "floor_m"})


def test_speeds_are_per_second_whatever_the_frame_rate():
    t = np.arange(61) / 60.0
    fast = np.stack([np.zeros_like(t), np.zeros_like(t), 0.8 * t], 1)[:, None]
    np.testing.assert_allclose(planar_speeds(fast, 60.0), 0.8)
    np.testing.assert_allclose(planar_speeds(fast[::2], 30.0), 0.8)


def test_a_walk_whose_legs_do_not_swing_skates_and_a_consistent_one_does_not():
    good = make_walk(seconds=3.0)
    frozen = make_walk(seconds=3.0, step_amp=0.0)    # the body moves, the feet stay under it
    g = motion_metrics(good.world_positions(), good.skeleton, good.fps)
    f = motion_metrics(frozen.world_positions(), frozen.skeleton, frozen.fps)
    assert g.skate_ratio < 0.05 and g.foot_slide_cm_s < 20
    assert f.skate_ratio == 1.0
    assert f.foot_slide_cm_s == pytest.approx(120.0, rel=0.05)     # make_walk's 1.2 m/s


def test_toe_tips_count_as_foot_points_when_the_positions_include_them():
    sk = tiny_skeleton()
    sk.end_sites = {3: np.array([0.0, 0.0, 0.05]), 6: np.array([0.0, 0.0, 0.05])}
    joints = tracks(30, still(0.1, 0.08), still(-0.1, 0.08))     # joints 8 cm up
    tips = joints[:, [3, 6]] + [0.0, -0.07, 0.05]                  # tips 1 cm up
    with_tips = motion_metrics(np.concatenate([joints, tips], axis=1), sk, FPS)
    assert with_tips.contact_fraction == 1.0
    assert with_tips.floating_cm == pytest.approx(1.0)
    assert motion_metrics(joints, sk, FPS).contact_fraction == 0.0
    with pytest.raises(ValueError, match=r"has 7 joints \(9 with its End Sites\)"):
        motion_metrics(np.concatenate([joints, tips[:, :1]], axis=1), sk, FPS)


def test_the_floor_estimate_is_the_height_the_feet_rest_at_despite_glitches():
    p = tracks(100, still(0.1, 0.12), still(-0.1, 0.12))
    p[:3, 2, 1] = -0.5            # three glitched frames
    assert estimate_floor(p, SK) == pytest.approx(0.12)
    assert estimate_floor(p, SK, percentile=0.0) == pytest.approx(-0.5)


@pytest.mark.parametrize("bad, kw, message", [
    (np.zeros((30, 7)), {}, r"shape \(T, P, 3\)"),
    (np.zeros((1, 7, 3)), {}, "at least 2 frames"),
    (np.zeros((30, 6, 3)), {}, "6 points but the skeleton has 7 joints"),
    (np.zeros((30, 7, 3)), {"fps": 0.0}, "fps must be a positive number"),
    (np.zeros((30, 7, 3)), {"up_axis": "w"}, "up_axis"),
    (np.zeros((30, 7, 3)), {"floor": math.nan}, "floor"),
    (np.zeros((30, 7, 3)), {"contact_height": -0.05}, "contact_height"),
])
def test_bad_inputs_are_refused_with_a_clear_message(bad, kw, message):
    kw = {"fps": FPS, **kw}
    with pytest.raises(ValueError, match=message):
        motion_metrics(bad, SK, **kw)


def test_a_non_finite_frame_is_refused_naming_the_frame():
    p = tracks(30, still(), still(-0.1))
    p[17, 4, 0] = np.nan
    with pytest.raises(ValueError, match="frame 17"):
        motion_metrics(p, SK, FPS)


# ---------------------------------------------------------------------------------------------
# Tracking metrics


def test_mpjpe_is_the_mean_distance_in_cm_without_alignment():
    ref = tracks(10, sliding(1.0), still(-0.1))
    moved = ref.copy()
    moved[:, :, 0] += 0.03
    moved[:, 0] += [0.0, 0.04, 0.0]       # the hips also 4 cm up: 5 cm off in all
    assert mpjpe_cm(ref, ref) == 0.0
    assert mpjpe_cm(moved, ref) == pytest.approx((6 * 3 + 5) / 7)
    with pytest.raises(ValueError, match="same shape"):
        mpjpe_cm(moved[:5], ref)


def test_root_relative_mpjpe_leaves_out_the_paths_error_and_keeps_the_poses():
    ref = tracks(10, sliding(1.0), still(-0.1))
    behind = ref - [0.3, 0.0, 0.0]          # the whole body 30 cm behind: only the path is off
    assert mpjpe_cm(behind, ref) == pytest.approx(30.0)
    assert root_relative_mpjpe_cm(behind, ref, root=0) == pytest.approx(0.0, abs=1e-9)
    bent = ref.copy()
    bent[:, 1:, 1] += 0.05                  # every point but the root 5 cm up
    assert root_relative_mpjpe_cm(bent, ref, root=0) == pytest.approx(5 * 6 / 7)
    with pytest.raises(ValueError, match="root must index"):
        root_relative_mpjpe_cm(ref, ref, root=7)


def test_falls_per_minute_and_survival_time():
    assert falls_per_minute([4.0, 20.0], 30.0) == pytest.approx(4.0)
    assert falls_per_minute([], 30.0) == 0.0
    assert survival_time([20.0, 4.0], 30.0) == 4.0
    assert survival_time([], 30.0) == 30.0
    with pytest.raises(ValueError, match="fall times"):
        survival_time([31.0], 30.0)
    with pytest.raises(ValueError, match="duration_s"):
        falls_per_minute([], 0.0)


def test_assist_share_is_the_mean_force_over_body_weight():
    mass, g = 60.0, 9.81
    half = np.tile([0.0, 0.0, 0.5 * mass * g], (50, 1))
    assert assist_share(half, mass) == pytest.approx(0.5)
    alternating = np.array([0.0, mass * g] * 10)
    assert assist_share(alternating, mass) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="mass"):
        assist_share(half, 0.0)
    with pytest.raises(ValueError, match="NaN"):
        assist_share([np.nan], mass)


# ---------------------------------------------------------------------------------------------
# Recorded mocap barely slides (the sanity check of the definitions)

# The MoDa file is in inches, whatever its README says: at 0.01 m per unit the actor stands
# 0.60 m tall, at 0.0254 she stands 1.52 m and walks the figure-8 at 1.7 m/s.
MODA_SCALE = 0.0254


def bandai_walks(data, n_per_kind=1, seed=0):
    """One take per (dataset, walk content, style), chosen at random with a fixed seed."""
    groups = defaultdict(list)
    for path in sorted((data / "bandai").glob("dataset-*/*_walk*_*.bvh.gz")):
        dataset, content, style = path.name.split("_")[:3]
        groups[dataset, content, style].append(path)
    rng = random.Random(seed)
    return [p for k in sorted(groups) for p in rng.sample(groups[k], n_per_kind)]


@pytest.mark.corpus
def test_recorded_bandai_walks_slide_little(shared_data):
    # Measured over one take of each of the 66 walk kinds: mean 4.1 cm/s, worst take 11.2
    # (dataset-1 walk-right sad), skate ratio at most 0.06. A stride of 7 kinds keeps the
    # test fast while covering both datasets and straight and turning walks.
    paths = bandai_walks(shared_data)[::7]
    assert len(paths) >= 9
    slides = []
    for path in paths:
        m = read_bvh(path)
        r = motion_metrics(m.world_positions(), m.skeleton, m.fps)
        assert r.foot_slide_cm_s < 15.0, path.name
        assert r.skate_ratio < 0.1, path.name
        assert r.penetration_max_cm < 0.5, path.name
        slides.append(r.foot_slide_cm_s)
    assert np.mean(slides) < 8.0


@pytest.mark.corpus
def test_the_bandai_floor_is_level_at_zero_under_toe_joints_4_cm_up(shared_data):
    # Why metrics default to floor = 0: the planted toe joint's height is the same in every take.
    for path in bandai_walks(shared_data)[::11]:
        m = read_bvh(path)
        assert 0.035 < estimate_floor(m.world_positions(), m.skeleton) < 0.05, path.name


@pytest.mark.corpus
def test_the_recorded_moda_walk_slides_little(shared_data):
    m = read_bvh(shared_data / "moda" / "AV_8Walk_Meredith_HVHA_Rep1.bvh", scale=MODA_SCALE)
    sk = m.skeleton
    assert [sk.names[j] for j in foot_points(sk)["left"]] == ["LeftFoot", "LeftToeBase"]
    head_top = m.world_end_sites()[sk.index("Head")][:, 1]
    assert 1.4 < np.median(head_top) < 1.9          # the scale is right
    m30 = m.resample(30.0)
    # Measured 9.6 cm/s and 0.004 at 30 fps (11.4 and 0.014 at 120 fps): its floor is tilted by
    # about 4 cm over the path, so contact is seen on fewer frames than on Bandai.
    r = motion_metrics(m30.world_positions(), sk, m30.fps)
    assert r.foot_slide_cm_s < 15.0
    assert r.skate_ratio < 0.05


def test_path_repair_measures_how_fast_and_far_the_anchoring_moved_the_reference():
    from physics.metrics import path_repair

    t = np.arange(31)[:, None] / 30.0
    anchor = np.hstack([-0.3 * t, np.full_like(t, -0.02), 0.4 * t])   # 0.5 m/s in the floor plane
    got = path_repair(anchor, 30.0)
    assert got["speed_cm_s"] == pytest.approx(50.0)
    assert got["max_cm"] == pytest.approx(50.0)
    assert got["vertical_mean_cm"] == pytest.approx(-2.0)
    with pytest.raises(ValueError, match="anchor"):
        path_repair(np.zeros((5, 2)), 30.0)
    with pytest.raises(ValueError, match="NaN"):
        path_repair(np.full((5, 3), np.nan), 30.0)
