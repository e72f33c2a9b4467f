"""The MJCF humanoid built from a BVH skeleton: it compiles, weighs and stands as stated, its
bodies sit where the BVH's forward kinematics puts the joints, its feet rest on the floor, and
skeletons that cannot make a human are refused with a reason."""
from __future__ import annotations

import re

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from physics import anthropometry as anth
from physics.frames import motion_to_qpos, qpos_to_pose, quat_apply, quat_mul, vec_to_mj
from physics.tracking import Tracker
from physics.mjcf import (MODELS_DIR, HumanoidConfig, ModelBuildError, build_humanoid, find_model,
                          joint_ranges, load_humanoid, plan_humanoid)
from walknet.bvh import Motion, Skeleton, read_bvh
from walknet.synthetic import make_walk, reframe_joint

MM = 1e-3


@pytest.fixture(scope="module")
def walk():
    return make_walk(seconds=3.0, turn_rate=0.4, seed=2)


@pytest.fixture(scope="module")
def humanoid(walk):
    return load_humanoid(build_humanoid(walk.skeleton, reference=walk))


def numeric(model, name):
    return float(model.numeric_data[model.numeric_adr[mujoco.mj_name2id(
        model, mujoco.mjtObj.mjOBJ_NUMERIC, name)]])


def head_top(model, data):
    """Highest point of the head capsule, metres above the floor."""
    g = model.geom("geom_Head").id
    half, r = model.geom_size[g][1], model.geom_size[g][0]
    axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
    return float(data.geom_xpos[g][2] + abs(axis[2]) * half + r)


def site_error(h, motion, frames):
    """Worst distance (m) between the model's joint sites and the BVH's joints."""
    data = mujoco.MjData(h.model)
    qpos = motion_to_qpos(h.layout, motion.rotations, motion.translations)
    world = vec_to_mj(motion.world_positions())
    ok = h.site_ids >= 0
    worst = 0.0
    for t in frames:
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(h.model, data)
        worst = max(worst, float(np.abs(data.site_xpos[h.site_ids[ok]] - world[t][ok]).max()))
    return worst


def lowest_sole(h, qpos):
    data = mujoco.MjData(h.model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(h.model, data)
    low = np.inf
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    for name in h.layout.sole_geoms:
        g = h.model.geom(name).id
        R = data.geom_xmat[g].reshape(3, 3)
        corners = data.geom_xpos[g] + (signs * h.model.geom_size[g]) @ R.T
        low = min(low, corners[:, 2].min())
    return float(low)


# --- the model as stated ---------------------------------------------------------------------


def test_compiles_with_the_stated_mass_and_standing_height(humanoid):
    m = humanoid.model
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)  # qpos0 is the mean standing pose on the floor
    assert m.body_mass.sum() == pytest.approx(73.0, abs=1e-6)
    assert numeric(m, "walknet_total_mass") == pytest.approx(73.0, abs=1e-4)
    stated = numeric(m, "walknet_standing_height")
    assert head_top(m, data) == pytest.approx(stated, abs=MM)
    # The synthetic figure's head top is at 1.70 m standing; the walk's mean pose bends a little.
    assert 1.66 < stated <= 1.705
    assert lowest_sole(humanoid, m.qpos0) == pytest.approx(0.0, abs=1e-5)


def test_body_mass_and_sex_choose_de_levas_table(walk):
    h = load_humanoid(build_humanoid(walk.skeleton, HumanoidConfig(body_mass=61.9, sex="female"),
                                     walk))
    masses = {h.model.body(i).name: h.model.body_mass[i] for i in range(1, h.model.nbody)}
    assert sum(masses.values()) == pytest.approx(61.9, abs=1e-5)
    female = anth.DE_LEVA["female"]
    assert masses["UpperLeg_L"] == pytest.approx(61.9 * female["thigh"].mass, rel=1e-3)
    assert masses["LowerArm_R"] == pytest.approx(61.9 * female["forearm"].mass, rel=1e-3)
    # Feet and toes share de Leva's foot.
    foot = masses["Foot_L"] + masses["Toes_L"]
    assert foot == pytest.approx(61.9 * female["foot"].mass, rel=1e-3)


def test_feet_and_toes_are_boxes_and_limbs_capsules(humanoid):
    m = humanoid.model
    kind = {m.geom(i).name: m.geom_type[i] for i in range(m.ngeom)}
    for side in "LR":
        assert kind[f"geom_Foot_{side}"] == mujoco.mjtGeom.mjGEOM_BOX
        assert kind[f"geom_Toes_{side}"] == mujoco.mjtGeom.mjGEOM_BOX
        for limb in ("UpperLeg", "LowerLeg", "UpperArm", "LowerArm"):
            assert kind[f"geom_{limb}_{side}"] == mujoco.mjtGeom.mjGEOM_CAPSULE


def test_every_hinge_has_a_servo_with_inertia_scaled_gains(humanoid):
    m = humanoid.model
    hinges = [i for i in range(m.njnt) if m.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE]
    assert m.nu == len(hinges) + 6  # one servo per hinge, six root assist servos (off)
    kp = {m.actuator(i).name: m.actuator_gainprm[i, 0] for i in range(len(hinges))}
    # The hip carries more than the wrist: gains follow the inertia each moves.
    assert kp["servo_UpperLeg_L_y"] > 20 * kp["servo_Hand_L_y"]
    assert all(m.actuator_gainprm[len(hinges):, 0] == 0)


def test_soles_are_softer_than_the_body_and_the_floor(humanoid, walk):
    m = humanoid.model
    for name in ("geom_Foot_L", "geom_Toes_L", "geom_Foot_R", "geom_Toes_R"):
        assert m.geom_solref[m.geom(name).id][0] == pytest.approx(HumanoidConfig().sole_timeconst)
    assert m.geom_solref[m.geom("floor").id][0] == pytest.approx(3 * HumanoidConfig().timestep)
    assert m.geom_solref[m.geom("geom_Hips").id][0] == pytest.approx(3 * HumanoidConfig().timestep)
    hard = load_humanoid(build_humanoid(walk.skeleton, HumanoidConfig(sole_timeconst=0.01),
                                        reference=walk)).model
    assert hard.geom_solref[hard.geom("geom_Foot_L").id][0] == pytest.approx(0.01)
    # Below two timesteps MuJoCo's contact goes unstable: refused.
    with pytest.raises(ModelBuildError, match="sole_timeconst"):
        build_humanoid(walk.skeleton, HumanoidConfig(sole_timeconst=0.005), reference=walk)


def test_torsional_friction_is_off_by_default_and_an_option(humanoid, walk):
    m = humanoid.model
    sole = m.geom("geom_Foot_L").id
    assert m.geom_condim[sole] == 3
    twisting = load_humanoid(build_humanoid(walk.skeleton, HumanoidConfig(torsional_friction=0.02),
                                            reference=walk)).model
    assert twisting.geom_condim[sole] == 4
    assert twisting.geom_friction[sole][1] == pytest.approx(0.02)
    with pytest.raises(ModelBuildError, match="torsional_friction"):
        build_humanoid(walk.skeleton, HumanoidConfig(torsional_friction=-1.0), reference=walk)


def test_the_noslip_pass_is_on_by_default_and_an_option(humanoid, walk):
    # MuJoCo's soft contacts let a loaded sole creep; the noslip pass removes that slip
    # (HumanoidConfig.noslip_iterations: its effect is measured in tracking_table.txt).
    assert humanoid.model.opt.noslip_iterations == HumanoidConfig().noslip_iterations > 0
    soft = load_humanoid(build_humanoid(walk.skeleton, HumanoidConfig(noslip_iterations=0),
                                        reference=walk)).model
    assert soft.opt.noslip_iterations == 0
    for bad in (-1, 2.5, True):
        with pytest.raises(ModelBuildError, match="noslip_iterations"):
            build_humanoid(walk.skeleton, HumanoidConfig(noslip_iterations=bad), reference=walk)


def test_building_is_deterministic(walk):
    assert build_humanoid(walk.skeleton, reference=walk) == build_humanoid(walk.skeleton,
                                                                           reference=walk)


# --- kinematics agree with the BVH -----------------------------------------------------------


def test_setting_joints_from_bvh_frames_puts_bodies_on_the_bvh_joints(walk, humanoid):
    assert site_error(humanoid, walk, range(0, walk.num_frames, 7)) < MM


def test_bandai_like_root_axes_give_the_same_agreement(walk):
    # Bandai's Hips axes are turned about 90 degrees; the model must not care.
    turned = reframe_joint(walk, "Hips", Rotation.from_euler("z", 90, degrees=True))
    h = load_humanoid(build_humanoid(turned.skeleton, reference=turned))
    assert site_error(h, turned, range(0, turned.num_frames, 11)) < MM


def test_qpos_and_pose_convert_back_and_forth_exactly(walk, humanoid):
    qpos = motion_to_qpos(humanoid.layout, walk.rotations, walk.translations)
    for t in (0, 31, 77):
        pose = qpos_to_pose(humanoid.layout, qpos[t], walk.frame(t))
        assert np.abs(pose.world_positions() - walk.frame(t).world_positions()).max() < 1e-6


def test_first_frame_feet_rest_on_the_floor(walk, humanoid):
    qpos = motion_to_qpos(humanoid.layout, walk.rotations[:1], walk.translations[:1])[0]
    # The synthetic take stands on y = 0; the model's soles meet it within a millimetre.
    assert abs(lowest_sole(humanoid, qpos)) < MM
    data = mujoco.MjData(humanoid.model)
    data.qpos[:] = qpos
    mujoco.mj_forward(humanoid.model, data)
    assert data.ncon > 0
    assert min(data.contact[i].dist for i in range(data.ncon)) > -MM


def test_zero_offset_finger_joints_are_merged_and_recorded(walk):
    sk = walk.skeleton
    names = sk.names + ["Hand_L_Thumb", "Hand_L_End"]
    hand = sk.index("Hand_L")
    parents = np.concatenate([sk.parents, [hand, hand]])
    offsets = np.vstack([sk.offsets, [0.0, 0.0, 0.0], [0.0, -0.08, 0.0]])
    channels = sk.channels + [("Zrotation", "Xrotation", "Yrotation")] * 2
    ends = dict(sk.end_sites)
    ends.pop(hand)
    ends[len(sk.names)] = np.array([0.0, 0.0, 0.04])
    ends[len(sk.names) + 1] = np.zeros(3)
    sk2 = Skeleton(names, parents, offsets, channels, ends)
    J = sk.num_joints
    rot = np.concatenate([walk.rotations, np.tile([0.0, 0.0, 0.0, 1.0], (walk.num_frames, 2, 1))],
                         axis=1)
    extra = np.broadcast_to(offsets[J:], (walk.num_frames, 2, 3))
    trans = np.concatenate([walk.translations, extra], axis=1)
    motion = Motion(sk2, rot, trans, walk.fps)
    h = load_humanoid(build_humanoid(sk2, reference=motion))
    assert h.layout.merged == {"Hand_L_Thumb": "Hand_L", "Hand_L_End": "Hand_L"}
    assert "Hand_L_Thumb" not in [h.model.body(i).name for i in range(h.model.nbody)]
    assert site_error(h, motion, range(0, motion.num_frames, 13)) < MM


def test_joint_ranges_cover_the_motions_with_the_margin(walk, humanoid):
    ranges = joint_ranges([walk], humanoid.layout, margin_deg=10.0)
    qpos = motion_to_qpos(humanoid.layout, walk.rotations, walk.translations)[:, 7:]
    margin = np.deg2rad(10.0)
    for k, body in enumerate(humanoid.layout.bodies[1:]):
        lo, hi = ranges[body.joint][:, 0], ranges[body.joint][:, 1]
        q = qpos[:, 3 * k: 3 * k + 3]
        np.testing.assert_allclose(lo, np.maximum(q.min(0) - margin, -np.pi), atol=1e-9)
        np.testing.assert_allclose(hi, np.minimum(q.max(0) + margin, np.pi), atol=1e-9)
    # Built with them, the model's limits are those numbers.
    h = load_humanoid(build_humanoid(walk.skeleton, reference=walk, ranges=ranges))
    j = h.model.joint("LowerLeg_L_y").id
    np.testing.assert_allclose(h.model.jnt_range[j], ranges["LowerLeg_L"][0], atol=1e-5)


# --- bad skeletons -----------------------------------------------------------------------------


def _variant(skeleton, change):
    sk = Skeleton.from_dict(skeleton.to_dict())
    change(sk)
    return sk


def test_a_zero_length_limb_bone_is_refused(walk):
    sk = _variant(walk.skeleton, lambda s: s.offsets.__setitem__(s.index("LowerLeg_R"), 0.0))
    with pytest.raises(ModelBuildError, match="zero-length bone.*LowerLeg_R"):
        build_humanoid(sk)


def test_missing_feet_are_refused(walk):
    sk = _variant(walk.skeleton, lambda s: s.names.__setitem__(s.index("Foot_L"), "Ankle_X"))
    with pytest.raises(ModelBuildError, match="no left foot"):
        build_humanoid(sk)


def test_a_joint_nobody_can_name_is_refused(walk):
    sk = _variant(walk.skeleton, lambda s: s.names.__setitem__(s.index("Chest"), "Thing42"))
    with pytest.raises(ModelBuildError, match="Thing42"):
        build_humanoid(sk)


@pytest.mark.parametrize("factor, unit", [(0.01 / 0.0254, "inches"), (10.0, "millimetres")])
def test_a_scale_far_from_human_is_refused_with_the_likely_unit(walk, factor, unit):
    sk = _variant(walk.skeleton, lambda s: s.offsets.__imul__(factor))
    sk.scale = 0.01
    rest = Motion(sk, walk.rotations[:1].copy(), walk.translations[:1] * factor, walk.fps)
    with pytest.raises(ModelBuildError, match=rf"stands about .* m tall.*{unit}"):
        build_humanoid(sk, reference=rest)


def test_bad_config_is_refused(walk):
    with pytest.raises(ModelBuildError, match="body_mass"):
        build_humanoid(walk.skeleton, HumanoidConfig(body_mass=-3.0))
    with pytest.raises(ModelBuildError, match="sex"):
        build_humanoid(walk.skeleton, HumanoidConfig(sex="robot"))


def test_a_model_without_a_layout_is_refused():
    with pytest.raises(ModelBuildError, match="not built by"):
        load_humanoid("<mujoco><worldbody/></mujoco>")


# --- the shipped models ---------------------------------------------------------------------------


@pytest.mark.parametrize("name, mass, joints", [("bandai", 73.0, 22), ("moda", 61.9, 23)])
def test_shipped_models_compile_weigh_and_stand_as_stated(name, mass, joints):
    text = (MODELS_DIR / f"{name}.xml").read_text()
    assert "walknet build-models" in text  # says how to regenerate it
    h = load_humanoid(MODELS_DIR / f"{name}.xml")
    data = mujoco.MjData(h.model)
    mujoco.mj_forward(h.model, data)
    assert h.model.body_mass.sum() == pytest.approx(mass, abs=1e-4)
    assert head_top(h.model, data) == pytest.approx(numeric(h.model, "walknet_standing_height"),
                                                    abs=MM)
    assert 1.45 < h.layout.standing_height < 1.85
    assert h.skeleton.num_joints == joints
    assert lowest_sole(h, h.model.qpos0) == pytest.approx(0.0, abs=1e-5)
    limited = h.model.jnt_limited[1:]
    assert limited.all()  # hinge ranges from the corpus


def test_synthetic_skeleton_has_no_shipped_model(walk):
    assert find_model(walk.skeleton) is None


# --- real frames (needs ../shared/data) ----------------------------------------------------------


@pytest.mark.corpus
def test_bandai_frames_agree_with_the_shipped_model(shared_data):
    take = read_bvh(shared_data / "bandai" / "dataset-1" / "dataset-1_walk_normal_001.bvh.gz")
    assert find_model(take.skeleton) == MODELS_DIR / "bandai.xml"
    h = load_humanoid(MODELS_DIR / "bandai.xml")
    assert site_error(h, take, range(0, take.num_frames, 9)) < MM
    # As recorded, the first frame's right toes (pushing off) dip 11 mm below y = 0; the
    # tracker's placement (the median over 2 s of each frame's lowest sole) lifts the take
    # 7 mm, leaving them 4 mm deep.
    qpos = motion_to_qpos(h.layout, take.rotations[:1], take.translations[:1])[0]
    assert -0.015 < lowest_sole(h, qpos) < 0.0
    tracker = Tracker(h, take)
    assert 0.0 < tracker.height_offset < 0.01
    assert abs(lowest_sole(h, tracker.data.qpos)) < 5 * MM


@pytest.mark.corpus
def test_moda_frames_agree_and_its_thumbs_are_merged(shared_data):
    take = read_bvh(shared_data / "moda" / "AV_8Walk_Meredith_HVHA_Rep1.bvh")
    assert take.skeleton.scale == pytest.approx(0.0254)  # inches, whatever its README says
    h = load_humanoid(MODELS_DIR / "moda.xml")
    assert h.layout.merged["LeftHandThumb1"] == "LeftHand"
    assert h.layout.merged["RightHand_End"] == "RightHand"
    assert site_error(h, take, range(0, take.num_frames, 40)) < MM
    # Its floor is tilted (see physics.metrics): the first frame floats by under 3 cm.
    qpos = motion_to_qpos(h.layout, take.rotations[:1], take.translations[:1])[0]
    assert 0.0 <= lowest_sole(h, qpos) < 0.03


@pytest.mark.corpus
def test_moda_in_the_wrong_unit_is_refused(shared_data):
    take = read_bvh(shared_data / "moda" / "AV_8Walk_Meredith_HVHA_Rep1.bvh", scale=0.01)
    with pytest.raises(ModelBuildError, match=re.escape("scale=0.0254")):
        plan_humanoid(take.skeleton, None, take)


@pytest.mark.parametrize("shape_a, shape_b", [((4,), (5, 4)), ((3, 1, 4), (3, 2, 4)), ((4,), (4,))])
def test_the_quaternion_products_are_scipys_under_broadcasting(shape_a, shape_b):
    rng = np.random.default_rng(3)
    a = Rotation.random(int(np.prod(shape_a[:-1])), random_state=rng).as_quat().reshape(shape_a)
    b = Rotation.random(int(np.prod(shape_b[:-1])), random_state=rng).as_quat().reshape(shape_b)
    v = rng.normal(size=shape_b[:-1] + (3,))
    qa, qb = (np.array(x).reshape(-1, 4) for x in np.broadcast_arrays(a, b))
    want = (Rotation.from_quat(qa) * Rotation.from_quat(qb)).as_quat()
    # q and -q are one rotation: compare up to sign.
    assert np.allclose(np.abs((quat_mul(a, b).reshape(-1, 4) * want).sum(axis=1)), 1.0,
                       atol=1e-12)
    vb = np.array(np.broadcast_to(v, np.broadcast_shapes(a.shape, b.shape)[:-1] + (3,)))
    assert np.allclose(quat_apply(a, v).reshape(-1, 3), Rotation.from_quat(qa).apply(
        vb.reshape(-1, 3)), atol=1e-12)
