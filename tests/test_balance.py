"""The balance controller (physics/balance.py, physics/qp.py, physics/reference.py,
physics/repair.py) as a specification.

Pure pieces first (friction pyramid, the condensed QP, capture-point stepping, reference repair),
then the controller on a humanoid built from the synthetic skeleton inside the Tracker: it runs as
``mode="balance"``, applies joint torques only, keeps a standing character up under a push,
counts and survives solver failures, and takes a live pose stream as well as a Motion. The
recorded-walk comparison with PD-only needs ../shared/data and skips without it.
"""
from __future__ import annotations

import copy
import dataclasses
import logging
import math

import mujoco
import numpy as np
import pytest

from physics.balance import (BalanceConfig, BalanceController, BalanceStats, Rows,
                             capture_point_error, com_feedback, lipm_omega, pyramid_basis,
                             pyramid_basis_batch, step_offset)
from physics.mjcf import build_humanoid, load_humanoid
from physics.qp import CondensedQP, condense, reduced_objective
from physics.reference import LandingPredictor, MotionReference, StreamReference
from physics.repair import (RepairConfig, flatten_rotations, floor_lift, foot_bodies,
                            foot_lock_offsets, leg_dofs, lock_feet, plant_offsets, planted_feet,
                            smooth_pose, swing_lift)
from physics.tracking import Tracker, TrackerConfig
from walknet.synthetic import make_walk


@pytest.fixture(scope="module")
def humanoid_xml():
    return build_humanoid(make_walk().skeleton, None, make_walk(seconds=3.0))


def walk_on(humanoid_xml, seconds: float, **walk):
    """(model, feet, qpos, fps): a synthetic walk of ``seconds`` posed on the test humanoid."""
    from physics.frames import motion_to_qpos

    hum = load_humanoid(humanoid_xml)
    motion = make_walk(seconds=seconds, **walk)
    qpos = motion_to_qpos(hum.layout, motion.rotations, motion.translations)
    return hum.model, foot_bodies(hum.model, hum.layout.sole_geoms), qpos, motion.fps


# --------------------------------------------------------------------------------------------
# Friction pyramid


@pytest.mark.parametrize("normal", [(0, 0, 1), (0.3, -0.2, 1.0), (1, 0, 0)])
def test_pyramid_edges_are_unit_vectors_inside_the_friction_cone(normal):
    mu = 0.8
    B = pyramid_basis(np.array(normal, float), mu, sides=4)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    assert B.shape == (3, 4)
    np.testing.assert_allclose(np.linalg.norm(B, axis=0), 1.0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        f = B @ rng.uniform(0, 1, 4)          # any force the pyramid can express
        fn = f @ n
        ft = np.linalg.norm(f - fn * n)
        assert fn > 0 and ft <= mu * fn + 1e-9


def test_pyramid_batch_matches_one_by_one():
    normals = np.array([[0, 0, 1.0], [0, 0, 1.0], [0.1, 0, 1.0]])
    batch = pyramid_basis_batch(normals, 0.7, 4)
    for i, n in enumerate(normals):
        np.testing.assert_allclose(batch[i], pyramid_basis(n, 0.7, 4))
    assert pyramid_basis_batch(np.zeros((0, 3)), 0.7, 4).shape == (0, 3, 4)


# --------------------------------------------------------------------------------------------
# Condensed QP


def _random_problem(seed=0, n=8, k=6, r=14, m=3):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(r, n)), rng.normal(size=(r, k)), rng.normal(size=r),
            rng.normal(size=(m, n)), rng.normal(size=(m, k)), rng.normal(size=m))


def test_condensing_is_exact_on_the_constraint_manifold():
    A_a, A_l, b, E_a, E_l, e = _random_problem()
    P, p, R, c = condense(A_a, A_l, b, E_a, E_l, e, eps_a=1e-4)
    lam = np.random.default_rng(1).uniform(0, 1, A_l.shape[1])
    a = P @ lam + p
    # a satisfies the equality rows for any lam ...
    np.testing.assert_allclose(E_a @ a + E_l @ lam, e, atol=1e-9)
    # ... and is the best a for that lam: the reduced objective equals the full one there.
    full = np.sum((A_a @ a + A_l @ lam - b) ** 2) + 1e-4 * a @ a
    np.testing.assert_allclose(np.sum((R @ lam - c) ** 2), full, rtol=1e-9)


def test_reduced_objective_is_the_condensed_rows_normal_equations():
    # The solver's Hessian and gradient come from the KKT multipliers, not from R: the same
    # numbers as R'R and -R'c.
    for seed in range(3):
        A_a, A_l, b, E_a, E_l, e = _random_problem(seed=seed)
        P, p, R, c = condense(A_a, A_l, b, E_a, E_l, e, eps_a=1e-4)
        P2, p2, H, g = reduced_objective(A_a, A_l, b, E_a, E_l, e, eps_a=1e-4)
        np.testing.assert_allclose(P2, P, atol=1e-12)
        np.testing.assert_allclose(p2, p, atol=1e-12)
        np.testing.assert_allclose(H, R.T @ R, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(g, -R.T @ c, rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(H, H.T)


def test_diagonal_rows_are_the_same_program_as_the_rows_written_out():
    A_a, A_l, b, E_a, E_l, e = _random_problem(seed=4)
    n, k = A_a.shape[1], A_l.shape[1]
    rng = np.random.default_rng(5)
    d, t = rng.uniform(0.1, 3.0, n), rng.normal(size=n)
    # The same rows as a matrix: sqrt(d_i) (a_i - t_i).
    A2 = np.vstack([A_a, np.diag(np.sqrt(d))])
    L2 = np.vstack([A_l, np.zeros((n, k))])
    b2 = np.concatenate([b, np.sqrt(d) * t])
    P, p, H, g = reduced_objective(A_a, A_l, b, E_a, E_l, e, 1e-4, diag=(d, t))
    P2, p2, H2, g2 = reduced_objective(A2, L2, b2, E_a, E_l, e, 1e-4)
    for x, y in ((P, P2), (p, p2), (H, H2), (g, g2)):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-10)
    # condense's rows with them give the same Hessian.
    _, _, R, c = condense(A_a, A_l, b, E_a, E_l, e, 1e-4, diag=(d, t))
    np.testing.assert_allclose(R.T @ R, H, rtol=1e-9, atol=1e-10)
    ub = np.full(k, 0.5)
    one = CondensedQP("daqp").solve(A_a, A_l, b, E_a, E_l, e, ub, diag=(d, t))
    two = CondensedQP("daqp").solve(A2, L2, b2, E_a, E_l, e, ub)
    assert one.ok and two.ok
    np.testing.assert_allclose(one.a, two.a, atol=1e-7)


def test_rows_keep_diagonal_blocks_as_weights_and_targets():
    rows = Rows(nv=3, k=1)
    assert rows.diagonal() is None
    rows.add_diagonal(np.array([1.0, 0.0, 4.0]), np.array([2.0, 5.0, 1.0]))
    rows.add_diagonal(1.0, np.array([0.0, 3.0, 6.0]))      # a second block adds up
    d, t = rows.diagonal()
    np.testing.assert_allclose(d, [2.0, 1.0, 5.0])
    np.testing.assert_allclose(t, [1.0, 3.0, 2.0])          # weighted means of the targets
    A_a, A_l, b = rows.stacked()
    assert A_a.shape == (0, 3) and A_l.shape == (0, 1) and b.shape == (0,)


def test_condensed_qp_matches_a_direct_solve_of_the_full_program():
    import casadi as ca

    A_a, A_l, b, E_a, E_l, e = _random_problem(seed=2)
    n, k = A_a.shape[1], A_l.shape[1]
    ub = np.full(k, 0.5)
    qp = CondensedQP("daqp", eps_a=1e-4, eps_l=1e-6)
    res = qp.solve(A_a, A_l, b, E_a, E_l, e, ub)
    assert res.ok, res.message
    # The same program, uncondensed, through another solver.
    A = np.hstack([A_a, A_l])
    H = 2 * (A.T @ A + np.diag(np.r_[np.full(n, 1e-4), np.full(k, 1e-6)]))
    g = -2 * A.T @ b
    full = ca.conic("full", "qpoases", {"h": ca.Sparsity.dense(n + k, n + k),
                                        "a": ca.Sparsity.dense(len(e), n + k)},
                    {"printLevel": "none"})
    sol = full(h=H, g=g, a=np.hstack([E_a, E_l]), lba=e, uba=e,
               lbx=np.r_[np.full(n, -1e9), np.zeros(k)], ubx=np.r_[np.full(n, 1e9), ub])
    x = np.asarray(sol["x"]).ravel()
    np.testing.assert_allclose(res.a, x[:n], atol=1e-5)
    np.testing.assert_allclose(res.lam, x[n:], atol=1e-5)
    assert np.all(res.lam >= -1e-9) and np.all(res.lam <= ub + 1e-9)


def test_the_qpoases_licence_banner_stays_out_of_the_users_output(capfd):
    A_a, A_l, b, E_a, E_l, e = _random_problem(seed=2)
    res = CondensedQP("qpoases").solve(A_a, A_l, b, E_a, E_l, e, np.full(A_l.shape[1], 0.5))
    assert res.ok, res.message
    assert "qpOASES" not in capfd.readouterr().out
    print("still printing")                       # the silencing ends with the construction
    assert "still printing" in capfd.readouterr().out


def test_condensed_qp_reports_failures_instead_of_raising():
    A_a, A_l, b, E_a, E_l, e = _random_problem(seed=3)
    qp = CondensedQP("daqp")
    degenerate = qp.solve(A_a, A_l, b, np.zeros_like(E_a), E_l, e, np.ones(A_l.shape[1]))
    assert not degenerate.ok and "degenerate" in degenerate.message
    nan = qp.solve(A_a, A_l, b * np.nan, E_a, E_l, e, np.ones(A_l.shape[1]))
    assert not nan.ok
    slow = CondensedQP("daqp", timeout_s=0.0).solve(A_a, A_l, b, E_a, E_l, e,
                                                    np.ones(A_l.shape[1]))
    assert not slow.ok and slow.message.startswith("time-out")
    refused = qp.solve(A_a, A_l, b, E_a, E_l, e, -np.ones(A_l.shape[1]))   # ub below lb = 0
    assert not refused.ok and "daqp" in refused.message
    # A solver that runs and fails (here on a reduced Hessian made non-convex behind the
    # constructor's back, which refuses a negative regulariser) says how.
    broken = CondensedQP("daqp")
    broken.eps_l = -1e3
    failed = broken.solve(A_a, A_l, b, E_a, E_l, e, np.ones(A_l.shape[1]))
    assert not failed.ok and "return status" in failed.message
    # A failure leaves no stale warm start behind: the next good problem solves as a fresh one.
    again = qp.solve(A_a, A_l, b, E_a, E_l, e, np.ones(A_l.shape[1]))
    fresh = CondensedQP("daqp").solve(A_a, A_l, b, E_a, E_l, e, np.ones(A_l.shape[1]))
    assert again.ok
    np.testing.assert_allclose(again.lam, fresh.lam, atol=1e-9)


def test_warm_started_solves_match_cold_ones():
    qp = CondensedQP("daqp")
    for seed in range(4):                     # same size k: each solve starts from the last
        A_a, A_l, b, E_a, E_l, e = _random_problem(seed=seed)
        ub = np.full(A_l.shape[1], 0.5)
        warm, cold = qp.solve(A_a, A_l, b, E_a, E_l, e, ub), CondensedQP("daqp").solve(
            A_a, A_l, b, E_a, E_l, e, ub)
        assert warm.ok and cold.ok
        np.testing.assert_allclose(warm.lam, cold.lam, atol=1e-8)
        np.testing.assert_allclose(warm.a, cold.a, atol=1e-8)


def test_unknown_solver_and_bad_regularisers_are_refused():
    with pytest.raises(ValueError, match="unknown QP solver"):
        CondensedQP("simplex")
    for bad in ({"eps_l": -1e-6}, {"eps_a": float("nan")}, {"eps_a": float("inf")},
                {"timeout_s": -1.0}, {"timeout_s": float("nan")}):
        with pytest.raises(ValueError, match="must be a number >= 0"):
            CondensedQP("daqp", **bad)
    CondensedQP("daqp", timeout_s=float("inf"))      # no time limit (offline runs)


# --------------------------------------------------------------------------------------------
# Stepping and repair


def test_step_offset_is_zero_on_the_reference_and_keeps_a_stance_offset():
    z = np.zeros(3)
    np.testing.assert_allclose(step_offset(z, z, z, 3.3, 0.3), 0.0)
    # Walker and stance foot both 5 cm to the side: land 5 cm to the side too (no drift term).
    s = np.array([0.0, 0.05, 0.0])
    np.testing.assert_allclose(step_offset(s, z, s, 3.3, 0.3, gain=1.0, drift=0.0), s)
    # With drift > 0 the step goes past that, so the error shrinks step by step.
    assert step_offset(s, z, s, 3.3, 0.3, drift=0.5)[1] == pytest.approx(0.075)


def test_step_offset_grows_with_the_time_to_touchdown_and_is_clipped():
    z = np.zeros(3)
    fast = np.array([0.3, 0.0, 0.0])                # 0.3 m/s faster than the reference
    early = step_offset(z, fast, z, 3.3, 0.05)
    late = step_offset(z, fast, z, 3.3, 0.4)
    assert 0 < early[0] < late[0]
    assert early[2] == 0.0
    big = step_offset(z, 10 * fast, z, 3.3, 0.4, limit=0.3)
    assert np.linalg.norm(big) == pytest.approx(0.3)


def test_a_sideways_step_gain_scales_only_the_step_across_the_heading():
    z = np.zeros(3)
    err = np.array([0.02, 0.03, 0.0])               # ahead and to the side of the reference
    side = np.array([0.0, 1.0, 0.0])
    same = step_offset(err, z, z, 3.3, 0.2, gain=1.2, limit=1.0)
    # The gain along the axis equal to the common one changes nothing.
    np.testing.assert_allclose(step_offset(err, z, z, 3.3, 0.2, gain=1.2, limit=1.0,
                                           lateral=side, lateral_gain=1.2), same)
    half = step_offset(err, z, z, 3.3, 0.2, gain=1.2, limit=1.0, lateral=side, lateral_gain=0.6)
    assert half[0] == pytest.approx(same[0])         # forward part as before
    assert half[1] == pytest.approx(0.5 * same[1])   # sideways part halved
    # No axis given: the sideways gain is not applied.
    np.testing.assert_allclose(step_offset(err, z, z, 3.3, 0.2, gain=1.2, limit=1.0,
                                           lateral_gain=0.6), same)


def test_the_sideways_axis_lies_across_the_walk_and_turns_with_the_root(humanoid_xml):
    model, feet, qpos, _ = walk_on(humanoid_xml, 2.0)
    ctl = BalanceController(model, feet, BalanceConfig(step_gain_lateral=1.0))
    travel = qpos[-1, :2] - qpos[0, :2]
    travel /= np.linalg.norm(travel)
    for q in qpos[::10]:
        axis = ctl._lateral_axis(q)
        assert axis[2] == 0.0 and np.linalg.norm(axis) == pytest.approx(1.0)
        # Across the straight walk, not along it (the pelvis turns some 10 degrees each way).
        assert abs(axis[:2] @ travel) < 0.3
    # The root turned a quarter turn about the vertical: the axis turns with it.
    q = qpos[0].copy()
    turn = np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, np.array([0.0, 0.0, 1.0]), np.pi / 2)
    mujoco.mju_mulQuat(q[3:7], turn, qpos[0, 3:7].copy())
    a0, a1 = ctl._lateral_axis(qpos[0]), ctl._lateral_axis(q)
    np.testing.assert_allclose(a1, [-a0[1], a0[0], 0.0], atol=1e-9)


def test_capture_point_error_is_position_plus_velocity_over_the_pendulum_frequency():
    z = np.zeros(3)
    np.testing.assert_allclose(capture_point_error(z, z, z, z, 3.3), [0.0, 0.0])
    ahead = np.array([0.1, 0.0, 0.5])             # 10 cm ahead; the height does not count
    np.testing.assert_allclose(capture_point_error(ahead, z, z, z, 3.3), [0.1, 0.0])
    # 0.33 m/s too fast sideways is as far from capturable as 10 cm off at omega 3.3 1/s.
    fast = np.array([0.0, 0.33, 0.0])
    np.testing.assert_allclose(capture_point_error(z, fast, z, z, 3.3), [0.0, 0.1])
    # The reference's own motion is subtracted: moving as the reference moves is no error.
    np.testing.assert_allclose(capture_point_error(ahead, fast, ahead, fast, 3.3), [0.0, 0.0])


def test_centre_of_mass_feedback_is_pd_held_to_its_limit_in_the_floor_plane_only():
    # Small errors: plain PD, whatever the limit.
    np.testing.assert_allclose(com_feedback([0.01, 0.0, 0.02], [0.0, 0.1, 0.0], 5.0, 14.0, 4.0),
                               [0.05, 1.4, 0.1])
    # A walker 10 cm behind and 0.5 m/s slow asks for 7.5 m/s^2 forward: held to 4, in the same
    # direction, while the vertical part (what the floor must push) is left as it is.
    fb = com_feedback([0.1, 0.0, 0.05], [0.5, 0.0, 0.1], 5.0, 14.0, 4.0)
    np.testing.assert_allclose(fb, [4.0, 0.0, 0.25 + 1.4])
    diagonal = com_feedback([0.0, 0.0, 0.0], [1.0, 1.0, 0.0], 0.0, 10.0, 4.0)
    np.testing.assert_allclose(diagonal[:2], [4.0 / math.sqrt(2)] * 2)
    # Unlimited: the PD term whole.
    np.testing.assert_allclose(com_feedback([0.1, 0.0, 0.0], [0.5, 0.0, 0.0], 5.0, 14.0),
                               [7.5, 0.0, 0.0])


def test_pendulum_frequency_holds_the_height_at_its_floor():
    assert lipm_omega(0.981, 9.81) == pytest.approx(math.sqrt(10.0))
    assert lipm_omega(0.1) == lipm_omega(-1.0) == pytest.approx(math.sqrt(9.81 / 0.3))


def test_balance_stats_report_the_capture_error_and_steps_at_the_limit():
    st = BalanceStats()
    assert st.to_dict()["capture_error_cm"] is None
    assert st.to_dict()["steps_at_limit_fraction"] is None
    st.capture_errors.extend([0.01, 0.02, 0.03, 0.50])
    st.steps, st.steps_at_limit = 4, 1
    d = st.to_dict()
    assert d["capture_error_cm"]["median"] == pytest.approx(2.5)
    assert d["capture_error_cm"]["max"] == pytest.approx(50.0)
    assert 3.0 < d["capture_error_cm"]["p95"] <= 50.0
    assert d["steps_at_limit_fraction"] == 0.25
    assert d["feedback_held_fraction"] is None and d["com_demand_median"] is None


def test_balance_stats_count_the_solves_whose_centre_of_mass_feedback_was_held():
    st = BalanceStats(com_limit=4.0)
    st.com_demands.extend([1.0, 3.9, 4.1, 9.0])
    d = st.to_dict()
    assert d["feedback_held_fraction"] == 0.5
    assert d["com_demand_median"] == pytest.approx(4.0)
    unlimited = BalanceStats()
    unlimited.com_demands.append(9.0)
    assert unlimited.feedback_held_fraction == 0.0


def test_swing_lift_raises_fast_and_skimming_feet_only():
    cfg = RepairConfig()
    slow_high = swing_lift(np.array([[0.2, 0, 0]]), np.array([0.10]), cfg)
    fast_high = swing_lift(np.array([[4.0, 0, 0]]), np.array([0.10]), cfg)
    fast_skim = swing_lift(np.array([[2.0, 0, 0]]), np.array([0.005]), cfg)
    assert slow_high[0] == 0.0
    assert fast_high[0] > 0.0 and fast_high[0] <= cfg.lift_max
    assert fast_skim[0] >= cfg.min_clearance - 0.005 - 1e-9


def test_floor_lift_raises_by_the_shallowest_planted_foot():
    cfg = RepairConfig(floor_window_s=1e-3)          # no smoothing: frame by frame
    clearance = np.array([[-0.01, -0.03],            # both planted below: lift by 1 cm
                          [-0.01, 0.20],             # one foot in the air: by its partner's
                          [0.005, -0.02]])           # one planted above: no lift
    speed = np.zeros((3, 2))
    np.testing.assert_allclose(floor_lift(clearance, speed, 30.0, cfg), [0.01, 0.01, 0.0])
    with pytest.raises(ValueError, match="same shape"):
        floor_lift(clearance, speed[:2], 30.0, cfg)


def test_planted_means_close_to_the_floor_and_slow():
    class Ref:
        foot_clearance = np.array([0.0, 0.0, 0.1])
        sole_vel = np.array([[0.1, 0, 0], [3.0, 0, 0], [0.0, 0, 0]])

    assert planted_feet(Ref, RepairConfig()).tolist() == [True, False, False]


def test_weighted_rows_stack_blocks_and_copy_reused_buffers():
    rows = Rows(nv=2, k=1)
    buf = np.array([[1.0, 2.0]])
    rows.add(4.0, buf, np.array([1.0]))
    buf[:] = 9.0                                   # a reused Jacobian buffer, overwritten
    rows.add(np.array([1.0, 9.0]), None, np.array([1.0, 1.0]), lam=np.array([[1.0], [2.0]]))
    A_a, A_l, b = rows.stacked()
    np.testing.assert_allclose(A_a, [[2.0, 4.0], [0.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(A_l, [[0.0], [1.0], [6.0]])
    np.testing.assert_allclose(b, [2.0, 1.0, 3.0])


def test_foot_lock_undoes_a_planted_slide_and_fades_out_over_the_swing():
    T, fps = 10, 10.0
    vel = np.zeros((T, 1, 3))
    vel[:, 0, 0] = 0.5                             # the sole slides forward at 0.5 m/s ...
    vel[:, 0, 2] = 0.3                             # ... and moves vertically (left alone)
    planted = np.zeros((T, 1), bool)
    planted[0:4] = planted[8:] = True              # stance, swing (4 frames), stance
    off = foot_lock_offsets(vel, planted, fps, limit=1.0)
    np.testing.assert_allclose(off[:4, 0, 0], [0.0, -0.05, -0.10, -0.15])
    assert np.all(off[..., 2] == 0.0)
    swing = off[4:8, 0, 0]                         # fades from the last stance value to zero
    assert np.all(np.diff(np.abs(np.r_[0.15, swing, 0.0])) < 0)
    assert off[8, 0, 0] == 0.0                     # the next stance starts from zero
    clipped = foot_lock_offsets(10 * vel, planted, fps, limit=0.2)
    assert np.linalg.norm(clipped, axis=-1).max() == pytest.approx(0.2)
    assert not np.any(foot_lock_offsets(0 * vel, planted, fps, 1.0))   # no slide, no lock
    with pytest.raises(ValueError, match="planted"):
        foot_lock_offsets(vel, planted[:5], fps, 1.0)


def test_lock_feet_moves_the_foot_by_its_offset_and_keeps_its_orientation(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 0.2)
    ref = MotionReference(model, qpos, fps, feet)
    off = np.zeros((len(ref.qpos), len(feet), 3))
    off[:, 0, 0] = 0.03
    q = lock_feet(model, ref.qpos, feet, leg_dofs(model, feet), off, RepairConfig())
    d0, d1 = mujoco.MjData(model), mujoco.MjData(model)
    d0.qpos[:], d1.qpos[:] = ref.qpos[2], q[2]
    mujoco.mj_kinematics(model, d0)
    mujoco.mj_kinematics(model, d1)
    np.testing.assert_allclose(d1.xpos[feet[0]] - d0.xpos[feet[0]], [0.03, 0, 0], atol=2e-3)
    np.testing.assert_allclose(d1.xpos[feet[1]], d0.xpos[feet[1]], atol=1e-9)   # other foot
    assert abs(abs(np.dot(d1.xquat[feet[0]], d0.xquat[feet[0]])) - 1.0) < 1e-4
    np.testing.assert_allclose(q[:, :7], ref.qpos[:, :7])                       # root kept


def test_plant_offsets_put_planted_soles_on_the_floor_and_fade_around_each_stance():
    fps, T = 10.0, 12
    clearance = np.full((T, 2), 0.05)
    planted = np.zeros((T, 2), bool)
    clearance[3:7, 0], planted[3:7, 0] = 0.008, True     # foot 0 stands 8 mm above the floor
    clearance[:, 1], planted[:, 1] = -0.1, True          # foot 1 deep below it, always planted
    cfg = RepairConfig(plant_limit=0.03, plant_fade_s=0.2)
    off = plant_offsets(clearance, planted, fps, cfg)
    np.testing.assert_allclose(off[3:7, 0], -0.008)       # down onto the floor while planted
    np.testing.assert_allclose(off[1:3, 0], [-0.008 / 3, -0.016 / 3])   # faded in before ...
    np.testing.assert_allclose(off[7:9, 0], [-0.016 / 3, -0.008 / 3])   # ... and out after
    assert np.all(off[[0, 9, 10, 11], 0] == 0.0)
    np.testing.assert_allclose(off[:, 1], 0.03)           # up, at most plant_limit
    with pytest.raises(ValueError, match="shape"):
        plant_offsets(clearance, planted[:5], fps, cfg)


def test_flatten_rotations_take_one_tilt_out_of_each_stance_and_fade_it():
    from scipy.spatial.transform import Rotation

    cfg = RepairConfig(flat_max_deg=6.0, plant_fade_s=0.2)
    fps, T = 10.0, 14

    def sole(deg):          # a sole pitched by ``deg`` about the world y axis
        a = np.radians(deg)
        return [np.sin(a), 0.0, np.cos(a)]

    # Foot 0: a stance (frames 3-8) that lands on its heel (20 deg), stands tilted 3 deg and
    # pushes off (12 deg); foot 1 never stands flat (a stance tilted 8 deg throughout).
    tilts = np.zeros((T, 2))
    tilts[:, 0] = [30, 30, 30, 20, 3, 3, 3, 3, 12, 30, 30, 30, 30, 30]
    tilts[:, 1] = 8.0
    up = np.array([[sole(a) for a in row] for row in tilts])
    planted = np.zeros((T, 2), bool)
    planted[3:9, 0] = True
    planted[:, 1] = True
    rot = flatten_rotations(up, planted, fps, cfg)
    # The stance's one rotation flattens its mid-stance: the 3 deg frames turn exactly flat,
    # the heel strike and the push-off turn by the same 3 deg (their roll keeps its shape).
    for t in range(3, 9):
        np.testing.assert_allclose(rot[t, 0], [0, -np.radians(3.0), 0], atol=1e-12)
    flat = Rotation.from_rotvec(rot[5, 0]).apply(up[5, 0])
    np.testing.assert_allclose(flat, [0, 0, 1], atol=1e-12)
    # Faded in before the landing and out after the push-off, over 0.2 s (two frames).
    np.testing.assert_allclose(rot[[1, 2, 9, 10], 0, 1], np.radians(-3.0) * np.array(
        [1 / 3, 2 / 3, 2 / 3, 1 / 3]), atol=1e-12)
    assert not np.any(rot[[0, 11, 12, 13], 0])
    assert not np.any(rot[:, 1])           # no frame of that stance is flat enough to judge by
    with pytest.raises(ValueError, match="planted"):
        flatten_rotations(up, planted[:5], fps, cfg)


def test_lock_feet_turns_a_foot_by_its_rotation(humanoid_xml):
    from scipy.spatial.transform import Rotation

    model, feet, qpos, _ = walk_on(humanoid_xml, 0.2)
    rot = np.zeros((len(qpos), len(feet), 3))
    rot[:, 1, 1] = np.radians(4.0)
    q = lock_feet(model, qpos, feet, leg_dofs(model, feet), np.zeros_like(rot), RepairConfig(),
                  rotations=rot)
    d0, d1 = mujoco.MjData(model), mujoco.MjData(model)
    d0.qpos[:], d1.qpos[:] = qpos[2], q[2]
    mujoco.mj_kinematics(model, d0)
    mujoco.mj_kinematics(model, d1)
    b = feet[1]
    xyzw = lambda wxyz: np.r_[wxyz[1:], wxyz[0]]
    turn = Rotation.from_quat(xyzw(d1.xquat[b])) * Rotation.from_quat(xyzw(d0.xquat[b])).inv()
    np.testing.assert_allclose(turn.as_rotvec(), [0, np.radians(4.0), 0], atol=2e-3)
    np.testing.assert_allclose(d1.xpos[b], d0.xpos[b], atol=2e-3)       # turned in place
    np.testing.assert_allclose(d1.xpos[feet[0]], d0.xpos[feet[0]], atol=1e-9)


def test_planted_reference_feet_stand_flat_on_the_floor(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 2.0)
    legs = leg_dofs(model, feet)
    # Knees bent (the synthetic walk's stance leg is straight, so no foot of it can go lower):
    # both feet drawn 3 cm up by the legs, then the body lowered 3 cm.
    up = np.zeros((len(qpos), len(feet), 3))
    up[..., 2] = 0.03
    bent = lock_feet(model, qpos, feet, legs, up, RepairConfig(lock_iterations=8))
    bent[:, 2] -= 0.03
    # Both ankles flexed 3 degrees more: the planted soles tilt and leave the floor.
    ankles = [model.jnt_qposadr[model.body_jntadr[b]] for b in feet]     # each foot's y hinge
    assert all(model.joint(model.body_jntadr[b]).name.endswith("_y") for b in feet)
    bent[:, ankles] += np.radians(3.0)
    plain = MotionReference(model, bent, fps, feet, RepairConfig(plant_feet=False))
    fixed = MotionReference(model, bent, fps, feet)
    stance = plain._planted & fixed._planted
    assert stance.sum() > 10

    def tilt(ref):
        return np.degrees(np.arccos(np.clip(ref.sole_up[..., 2], -1, 1)))[stance]

    assert np.median(tilt(plain)) > 2.5
    # One rotation per stance: the synthetic foot's own roll during the stance remains.
    assert np.median(tilt(fixed)) < min(1.0, 0.25 * np.median(tilt(plain)))
    assert np.median(np.abs(fixed.foot_clearance[stance])) < 0.001
    # Only the legs and toes moved, the root only by the floor repair's lift.
    toes = np.flatnonzero(np.isin(model.body_parentid[model.dof_bodyid], feet))
    moved = np.concatenate(legs + [toes])
    others = np.setdiff1d(np.arange(6, model.nv), moved) + 1      # those hinges' qpos
    np.testing.assert_allclose(fixed.qpos[:, others], bent[:, others])
    np.testing.assert_allclose(fixed.qpos[:, 3:7], bent[:, 3:7])


def test_a_reference_tipped_onto_its_heels_is_reported_standing_on_sole_edges(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 2.0)
    assert MotionReference(model, qpos, fps, feet).support_check().unsupported < 0.05
    # Both ankles flexed 20 degrees: planted feet stand on their heels' edges, which the
    # one-rotation-per-stance flattening leaves as they are (no flat frame to take it from).
    ankles = [model.jnt_qposadr[model.body_jntadr[b]] for b in feet]
    tipped = qpos.copy()
    tipped[:, ankles] += np.radians(20.0)
    check = MotionReference(model, tipped, fps, feet).support_check()
    assert check.frames > 0.9 * len(qpos)
    assert check.unsupported > 0.5


def test_feet_that_are_not_boxes_are_planted_but_not_turned(humanoid_xml):
    import copy

    model, feet, qpos, fps = walk_on(humanoid_xml, 1.0)
    round_feet = copy.copy(model)
    soles = [g for g in range(model.ngeom) if model.geom_bodyid[g] in feet]
    round_feet.geom_type[soles] = mujoco.mjtGeom.mjGEOM_SPHERE   # no face to lay flat
    planted = MotionReference(round_feet, qpos, fps, feet)
    never_turned = MotionReference(round_feet, qpos, fps, feet, RepairConfig(flat_max_deg=0.0))
    np.testing.assert_array_equal(planted.qpos, never_turned.qpos)


def test_foot_lock_on_a_motion_reference_slows_its_planted_soles(humanoid_xml):
    from physics.frames import motion_to_qpos

    hum = load_humanoid(humanoid_xml)
    walk = make_walk(seconds=2.0)
    qpos = motion_to_qpos(hum.layout, walk.rotations, walk.translations)
    qpos[:, 0] += 0.3 * np.arange(len(qpos)) / walk.fps       # the body skates: feet slide
    feet = foot_bodies(hum.model, hum.layout.sole_geoms)
    plain = MotionReference(hum.model, qpos, walk.fps, feet)
    locked = MotionReference(hum.model, qpos, walk.fps, feet, RepairConfig(foot_lock=True))
    stance = plain._planted

    def slide(ref):
        return np.linalg.norm(ref.sole_vel[..., :2], axis=-1)[stance].mean()

    assert np.any(locked.foot_lock)
    assert slide(locked) < 0.5 * slide(plain)


def test_repair_config_refuses_negative_values():
    with pytest.raises(ValueError, match="lift_gain"):
        RepairConfig(lift_gain=-1.0)
    with pytest.raises(ValueError, match="plant_limit"):
        RepairConfig(plant_limit=float("nan"))
    with pytest.raises(ValueError, match="flat_max_deg"):
        RepairConfig(flat_max_deg=-1.0)
    with pytest.raises(ValueError, match="pose_smoothing_s"):
        RepairConfig(pose_smoothing_s=-0.1)


def test_pose_smoothing_takes_out_frame_to_frame_jitter_and_keeps_slow_motion():
    T = 90
    t = np.arange(T) / 30.0
    angle = 0.4 * np.sin(2 * np.pi * 1.0 * t) + 0.05 * (-1.0) ** np.arange(T)   # 1 Hz + jitter
    q = np.zeros((T, 2, 4))
    q[:, 0, 2], q[:, 0, 3] = np.sin(angle / 2), np.cos(angle / 2)            # about z
    q[:, 1, 3] = 1.0
    q[1::2, 1] *= -1.0          # the same rotation written as -q every other frame
    tr = np.zeros((T, 2, 3))
    tr[:, 0, 0] = np.linspace(0.0, 1.0, T) + 0.01 * (-1.0) ** np.arange(T)
    qs, ts = smooth_pose(q, tr, sigma=2.0)
    np.testing.assert_allclose(np.linalg.norm(qs, axis=-1), 1.0)
    smoothed = 2 * np.arctan2(qs[:, 0, 2], qs[:, 0, 3])
    inner = slice(10, -10)
    # The jitter (15 Hz) is gone: frame-to-frame curvature 0.2 rad before, about the 1 Hz
    # swing's own 0.018 after; the swing is kept to within a few hundredths.
    assert np.abs(np.diff(angle[inner], 2)).max() > 0.15
    assert np.abs(np.diff(smoothed[inner], 2)).max() < 0.02
    np.testing.assert_allclose(smoothed[inner], 0.4 * np.sin(2 * np.pi * t[inner]), atol=0.04)
    # -q is q: the flipped identity stays the identity rather than averaging to nothing.
    np.testing.assert_allclose(np.abs(qs[:, 1, 3]), 1.0)
    np.testing.assert_allclose(ts[inner, 0, 0], np.linspace(0.0, 1.0, T)[inner], atol=1e-3)
    # Zero frames: unchanged copies.
    q0, t0 = smooth_pose(q, tr, 0.0)
    np.testing.assert_array_equal(q0, q)
    assert q0 is not q
    with pytest.raises(ValueError, match="sigma"):
        smooth_pose(q, tr, -1.0)
    with pytest.raises(ValueError, match=r"\(T, J, 4\)"):
        smooth_pose(q[..., :3], tr, 1.0)


def test_balance_config_refuses_bad_values():
    with pytest.raises(ValueError, match="control_hz"):
        BalanceConfig(control_hz=0.0)
    with pytest.raises(ValueError, match="pyramid"):
        BalanceConfig(sides=2)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="com_feedback_limit"):
            BalanceConfig(com_feedback_limit=bad)
    assert BalanceConfig(com_feedback_limit=math.inf).com_feedback_limit == math.inf
    for bad in (-0.5, math.inf):
        with pytest.raises(ValueError, match="step_gain_lateral"):
            BalanceConfig(step_gain_lateral=bad)
    assert math.isnan(BalanceConfig().step_gain_lateral)      # the common gain by default


# --------------------------------------------------------------------------------------------
# References


def test_motion_reference_interpolates_and_finds_the_feet(humanoid_xml):
    from physics.frames import motion_to_qpos

    hum = load_humanoid(humanoid_xml)
    walk = make_walk(seconds=2.0)
    qpos = motion_to_qpos(hum.layout, walk.rotations, walk.translations)
    feet = foot_bodies(hum.model, hum.layout.sole_geoms)
    assert len(feet) == 2
    ref = MotionReference(hum.model, qpos, walk.fps, feet,
                          RepairConfig(plant_feet=False, com_shift=False))
    # Without the planting and centre-of-mass repairs the only change to the frames is the floor
    # repair's lift.
    np.testing.assert_allclose(ref.qpos[:, 2] - qpos[:, 2], ref.floor_lift, atol=1e-12)
    np.testing.assert_allclose(np.delete(ref.qpos, 2, axis=1), np.delete(qpos, 2, axis=1))
    np.testing.assert_allclose(ref.at(1 / walk.fps).qpos, ref.qpos[1], atol=1e-9)
    mid = ref.at(0.5 / walk.fps)
    assert np.all(np.isfinite(mid.qvel)) and np.all(np.isfinite(mid.com))
    # A walk plants each foot at some point, and its stance feet stand on the floor.
    assert np.any(ref.time_to_plant == 0, axis=0).all()
    # Each frame's time to plant is the time to that foot's next planted frame (the take's end
    # where it plants no more).
    T = len(qpos)
    for f in range(len(feet)):
        for t in range(T):
            later = np.flatnonzero(ref._planted[t:, f])
            want = (later[0] if len(later) else T - 1 - t) / walk.fps
            assert ref.time_to_plant[t, f] == pytest.approx(want, abs=1e-12)
    assert ref.foot_clearance.min() > -0.02
    with pytest.raises(ValueError, match="NaN"):
        MotionReference(hum.model, qpos * np.nan, walk.fps, feet)
    with pytest.raises(ValueError, match="shape"):
        MotionReference(hum.model, qpos[:1], walk.fps, feet)


def _same_reference(a: MotionReference, b: MotionReference, atol: float) -> None:
    """Everything but the landing times (a stream predicts its own)."""
    for name in ("qpos", "qvel", "qacc", "com", "com_vel", "com_acc", "foot_pos", "foot_vel",
                 "foot_acc", "foot_quat", "foot_angvel", "foot_clearance", "sole_vel",
                 "sole_point", "sole_up", "sole_corners", "_dq"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=atol, err_msg=name)
    sl, _ = a._slices[-1]
    np.testing.assert_allclose(np.delete(a._packed, np.r_[sl], axis=1),
                               np.delete(b._packed, np.r_[sl], axis=1), atol=atol)


def test_the_floor_lift_moves_the_kinematics_as_recomputing_them_would(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 2.0)
    sunk = qpos.copy()
    sunk[:, 2] -= 0.04 + 0.02 * np.sin(np.arange(len(qpos)) / 5)   # feet below the floor
    repair = RepairConfig(plant_feet=False, com_shift=False)
    lifted = MotionReference(model, sunk, fps, feet, repair)
    assert lifted.floor_lift.min() > 0.005 and np.ptp(lifted.floor_lift) > 0.02
    # Recomputed from the lifted frames, pose by pose.
    direct = copy.copy(lifted)
    direct._kinematics()
    _same_reference(lifted, direct, atol=1e-9)


def test_reference_derivatives_are_numpys_central_differences_exactly(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 1.0)
    ref = MotionReference(model, qpos, fps, feet)
    dt = 1.0 / fps
    for d, f in (("qacc", "qvel"), ("com_vel", "com"), ("com_acc", "com_vel"),
                 ("foot_acc", "foot_vel"), ("foot_angacc", "foot_angvel")):
        np.testing.assert_array_equal(getattr(ref, d), np.gradient(getattr(ref, f), dt, axis=0),
                                      err_msg=d)
    two = MotionReference(model, qpos[:2], fps, feet)       # one-sided at both ends
    np.testing.assert_array_equal(two.com_vel, np.gradient(two.com, dt, axis=0))


def test_a_stream_tells_a_continuation_from_a_jump(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 1.0)
    stream = StreamReference(model, fps, feet)
    for i in range(4):
        stream.push(i / fps, qpos[i], qpos[i + 1])
    assert len(stream._frames) == 5
    # A start frame within rounding of the last one continues the window ...
    stream.push(4 / fps, qpos[4] * (1 + 1e-9), qpos[5])
    assert len(stream._frames) == 6
    # ... one elsewhere (a reset) starts a new one.
    stream.push(5 / fps, qpos[0], qpos[1])
    assert len(stream._frames) == 2


def test_a_stream_reuses_each_frames_kinematics_and_answers_as_a_fresh_window(humanoid_xml):
    # Without the planting (below) a stream's reference is the window's own.
    model, feet, qpos, fps = walk_on(humanoid_xml, 2.0)
    stream = StreamReference(model, fps, feet, RepairConfig(plant_feet=False))
    for i in range(12):
        stream.push(i / fps, qpos[i], qpos[i + 1])
        window = qpos[max(0, i + 2 - stream.window):i + 2]
        # Only the window's own frames are kept.
        assert set(stream._poses) == {q.tobytes() for q in window}
        fresh = MotionReference(model, window, fps, feet, stream.repair)
        _same_reference(stream._ref, fresh, atol=1e-12)
        t = (i + 0.3) / fps
        np.testing.assert_allclose(stream.at(t).com, fresh.at(t - stream._t0).com, atol=1e-12)
    with pytest.raises(ValueError, match="same model"):
        MotionReference(load_humanoid(humanoid_xml).model, qpos[:4], fps, feet, like=stream._ref)


def test_a_stream_plants_each_frame_once_as_the_figure_reaches_it(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 3.0)
    qpos = qpos.copy()
    for b in feet:              # soles tilted 6 degrees: the planting turns them flat
        qpos[:, model.jnt_qposadr[np.flatnonzero(model.jnt_bodyid == b)[0]]] += 0.1
    ahead = 2
    planted_stream = StreamReference(model, fps, feet)
    plain = StreamReference(model, fps, feet, RepairConfig(plant_feet=False))
    whole = MotionReference(model, qpos, fps, feet, RepairConfig(com_shift=False))
    assert planted_stream.repair.plant_feet and not plain.repair.plant_feet
    kept, tilt, lowest = {}, {"planted": [], "plain": []}, []
    for i in range(len(qpos) - 1 - ahead):
        for stream in (planted_stream, plain):
            stream.push(i / fps, qpos[i], qpos[i + 1], list(qpos[i + 2:i + 2 + ahead]))
        ref = planted_stream._ref
        now = len(planted_stream._frames) - 1
        # The present frame, once planted, stays as it was in every later window.
        kept[qpos[i + 1].tobytes()] = ref.qpos[now].copy()
        for j, q in enumerate(planted_stream._frames[:now]):
            if q.tobytes() in kept:
                np.testing.assert_array_equal(ref.qpos[j], kept[q.tobytes()])
        for name, r in (("planted", ref), ("plain", plain._ref)):
            standing = r._planted[now]
            tilt[name] += list(np.degrees(np.arccos(r.sole_up[now][standing][:, 2])))
        lowest += list(ref.foot_clearance[now] - whole.foot_clearance[i + 1])
    assert len(planted_stream._planting) <= planted_stream.window
    # Planted, the standing soles are flat as the whole take's planting makes them, and their
    # lowest points as high as there.
    assert np.median(tilt["planted"]) < 1.0 < 4.0 < np.median(tilt["plain"])
    assert np.median(np.abs(lowest)) < 0.003


def test_landings_are_predicted_from_the_streams_earlier_swings():
    fps = 10.0
    pred = LandingPredictor(2, fps, default_s=0.25)
    # Foot 0 swings for 4 frames, twice; foot 1 stands throughout.
    gait = [True] * 2 + [False] * 4 + [True] * 3 + [False] * 4 + [True] * 2
    out = np.array([pred.update(np.array([g, True])) for g in gait])
    assert np.all(out[:, 1] == 0.0) and np.all(out[np.array(gait), 0] == 0.0)
    # The first swing: nothing learnt yet, the default; the second: 4 frames less those gone.
    np.testing.assert_allclose(out[2:6, 0], 0.25)
    np.testing.assert_allclose(out[9:13, 0], [0.4, 0.3, 0.2, 0.1])
    assert list(pred.swings) == [4, 4]
    # An overdue foot lands "now"; a swing cut by a jump is not learnt.
    late = [pred.update(np.array([False, True]))[0] for _ in range(6)]
    assert late[0] == pytest.approx(0.4) and late[-1] == 0.0
    pred.restart()
    pred.update(np.array([True, True]))
    assert list(pred.swings) == [4, 4]


def test_a_stream_gives_the_controller_landing_times_once_it_has_seen_a_step(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 3.0)
    stream = StreamReference(model, fps, feet, default_landing_s=0.25)
    whole = MotionReference(model, qpos, fps, feet, RepairConfig(plant_feet=False,
                                                                 com_shift=False))
    seen = []
    for i in range(len(qpos) - 1):
        stream.push(i / fps, qpos[i], qpos[i + 1])
        seen.append(stream.at((i + 0.5) / fps).time_to_plant)
    seen = np.array(seen)
    assert np.all(seen >= 0) and len(stream.landing.swings) >= 2
    # After the first steps, the prediction of a swinging foot's landing is within a frame of
    # the take's own landings, where the default would be four frames off.
    late = slice(len(seen) // 2, None)
    truth = 0.5 * (whole.time_to_plant[:-1] + whole.time_to_plant[1:])[late]
    swing = truth > 0
    assert np.median(np.abs(seen[late] - truth)[swing]) < 1.0 / fps
    assert np.median(np.abs(0.25 - truth)[swing]) > 3.0 / fps


def test_stream_reference_answers_from_the_frames_it_was_given(humanoid_xml):
    from physics.frames import motion_to_qpos

    hum = load_humanoid(humanoid_xml)
    walk = make_walk(seconds=1.0)
    qpos = motion_to_qpos(hum.layout, walk.rotations, walk.translations)
    feet = foot_bodies(hum.model, hum.layout.sole_geoms)
    stream = StreamReference(hum.model, walk.fps, feet)
    with pytest.raises(RuntimeError):
        stream.at(0.0)
    for i in range(5):
        stream.push(i / walk.fps, qpos[i], qpos[i + 1])
    state = stream.at(4.5 / walk.fps)
    assert state.time_to_plant.shape == (len(feet),)
    # The planting runs frame by frame (physics/planting.py); the repairs that look further
    # ahead of the stream are off for a live one.
    assert stream.repair.plant_feet
    looking = RepairConfig(com_shift=True, pose_smoothing_s=0.1)
    assert not StreamReference(hum.model, walk.fps, feet, looking).repair.com_shift
    assert StreamReference(hum.model, walk.fps, feet, looking).repair.pose_smoothing_s == 0.0
    full = MotionReference(hum.model, qpos, walk.fps, feet,
                           RepairConfig(com_shift=False)).at(4.5 / walk.fps)
    # The floor and planting repairs see different windows: the root's height and the legs may
    # differ a little, nothing else.
    model = hum.model
    legs = np.concatenate(leg_dofs(model, feet)
                          + [np.flatnonzero(np.isin(model.body_parentid[model.dof_bodyid], feet))])
    rest = np.setdiff1d(np.arange(model.nq), np.r_[2, legs + 1])
    np.testing.assert_allclose(state.qpos[rest], full.qpos[rest], atol=1e-9)
    np.testing.assert_allclose(state.qpos[legs + 1], full.qpos[legs + 1], atol=0.01)
    assert abs(state.qpos[2] - full.qpos[2]) < 0.01


# --------------------------------------------------------------------------------------------
# The controller inside the Tracker


def _standing(seconds=2.5):
    return make_walk(seconds=seconds, speed=0.0)


def _track(xml, motion, mode, frames, push=None, config=None, reference=None):
    """Run ``frames`` frames; ``push`` = (force (3,), first frame, last frame) on the root."""
    cfg = TrackerConfig(mode=mode)
    # The solver's wall-clock time-out depends on how loaded the machine is; these tests check
    # behaviour, so they give it room (the time-out path has a test of its own).
    cfg.balance = config if config is not None else BalanceConfig(solve_timeout_s=10.0)
    tracker = Tracker(xml, reference if reference is not None else motion, cfg)
    wrench = []
    for i in range(frames):
        if push is not None:
            force, a, b = push
            tracker.data.xfrc_applied[tracker.root_body, :3] = force if a <= i < b else 0.0
        tracker.step()
        wrench.append(np.abs(tracker.data.qfrc_applied[:6]).max())
    return tracker, max(wrench)


def test_balance_is_a_tracker_mode_that_applies_joint_torques_only(humanoid_xml):
    walk = make_walk(seconds=1.5)
    tracker, root_wrench = _track(humanoid_xml, walk, "balance", 30)
    assert tracker.mode == "balance"
    st = tracker.controller.stats
    # One solve per control period over the 30 frames (1 s), none failing.
    assert st.solves >= 0.9 * BalanceConfig().control_hz * 30 / walk.fps
    assert st.failures == 0
    assert root_wrench == 0.0                                   # no residual wrench
    assert not np.any(tracker.data.xfrc_applied)
    # The servos are off: every joint torque comes from the QP.
    assert np.all(tracker.model.actuator_gainprm[tracker.servos, 0] == 0.0)


def test_the_balance_mode_tracks_a_whole_motion_smoothed_and_judges_it_as_given(humanoid_xml):
    walk = make_walk(seconds=1.0)
    smooth_cfg = TrackerConfig(mode="balance", repair=RepairConfig(pose_smoothing_s=2 / 30))
    smooth = Tracker(humanoid_xml, walk, smooth_cfg)
    rot, _ = smooth.tracked_pose
    turned = 2 * np.arccos(np.clip(np.abs(np.sum(rot * walk.rotations, axis=-1)), 0.0, 1.0))
    assert 1e-3 < turned.max() < 0.2            # radians: a couple of frames' blur
    sharp = Tracker(humanoid_xml, walk, TrackerConfig(mode="balance"))     # off by default
    np.testing.assert_array_equal(sharp.tracked_pose[0], walk.rotations)
    # The controller's reference is built from the smoothed pose, the metrics' from the input.
    assert np.abs(smooth.controller._reference.qpos - sharp.controller._reference.qpos).max() > 0
    result = smooth.run(max_frames=5)
    np.testing.assert_allclose(result.kinematic.rotations, walk.rotations[:6])
    # Other modes track the Motion as given.
    pd = Tracker(humanoid_xml, walk, TrackerConfig(mode="pd"))
    np.testing.assert_array_equal(pd.tracked_pose[0], walk.rotations)


def test_balance_starts_and_resets_on_the_repaired_reference(humanoid_xml):
    # Started on the frames as given, a foot the repair plants a centimetre lower (or flatter)
    # would land with an impact in the first substeps.
    walk = make_walk(seconds=1.0)
    tracker = Tracker(humanoid_xml, walk, TrackerConfig(mode="balance"))
    ref = tracker.controller._reference
    d, nv = tracker.data, tracker.model.nv
    np.testing.assert_allclose(d.qpos, ref.at(0.0).qpos, atol=1e-12)
    np.testing.assert_allclose(d.qvel, ref.at(0.0).qvel)
    assert np.abs(d.qpos - tracker._q_ref).max() > 1e-4     # the repair did move the legs
    # A reset after a fall lands on the repaired state of that instant, at rest after a jump.
    q, v = tracker._start_state(0.5, tracker._q_ref, np.ones(nv))
    np.testing.assert_allclose(q, ref.at(0.5).qpos, atol=1e-12)
    np.testing.assert_allclose(v, ref.at(0.5).qvel)
    _, v = tracker._start_state(0.5, tracker._q_ref, np.zeros(nv))
    assert not v.any()
    # Hinge angles the reference unwrapped past a whole turn start on the tracker's branch.
    ref.qpos[:, 10] += 4 * np.pi
    ref._kinematics()
    q, _ = tracker._start_state(0.5, tracker._q_ref, np.ones(nv))
    np.testing.assert_allclose(q, ref.at(0.5).qpos - np.eye(len(q))[10] * 4 * np.pi, atol=1e-9)
    # The joint-space modes start on the reference as given.
    pd = Tracker(humanoid_xml, walk, TrackerConfig(mode="pd"))
    np.testing.assert_allclose(pd.data.qpos, pd._q_ref)


def test_the_time_budget_counts_the_repair_and_the_qp_inside_the_tracking_time(humanoid_xml):
    walk = make_walk(seconds=0.5)
    tracker = Tracker(humanoid_xml, walk, TrackerConfig(mode="balance"))
    assert 0 < tracker.repair_s == tracker.wall_s      # nothing tracked yet but the repair
    result = tracker.run()
    st = tracker.controller.stats
    assert st.solves > 0
    assert 0 < st.qp_time_s < st.solve_time_s < result.wall_s - tracker.repair_s
    assert st.to_dict()["mean_qp_ms"] == pytest.approx(1e3 * st.qp_time_s / st.solves)
    pd = Tracker(humanoid_xml, walk, TrackerConfig(mode="pd"))
    assert pd.repair_s < 0.1 * tracker.repair_s         # the joint-space modes repair nothing


def test_hinge_errors_are_taken_the_short_way_round(humanoid_xml):
    from physics.balance import wrap_angle

    np.testing.assert_allclose(wrap_angle(np.array([0.5, 2 * np.pi + 0.5, -4 * np.pi - 0.5])),
                               [0.5, 0.5, -0.5], atol=1e-12)
    tracker, _ = _track(humanoid_xml, make_walk(seconds=1.0), "balance", 3)
    ctrl, d = tracker.controller.controller, tracker.data
    ref = tracker.controller.reference_at(d.time)
    turned = dataclasses.replace(ref, qpos=ref.qpos.copy())
    turned.qpos[ctrl._hinge_qpos] += 2 * np.pi          # the same pose, a turn further on
    targets = []
    for r in (ref, turned):
        rows = Rows(tracker.model.nv, 0)
        ctrl._joint_rows(rows, d, r, np.zeros(len(ctrl.feet), bool))
        targets.append(rows.diagonal()[1])
    np.testing.assert_allclose(targets[1], targets[0], atol=1e-9)


def test_the_plan_hold_on_hinges_equals_the_configuration_manifold_formula(humanoid_xml):
    tracker, _ = _track(humanoid_xml, make_walk(seconds=1.0), "balance", 5)
    ctrl, d = tracker.controller.controller, tracker.data
    assert ctrl._flat_joints                     # the built humanoid has hinges below the root
    d.time = ctrl._plan_t + 0.004                # a substep and a bit into the plan
    d.qpos[7:] += 0.01
    flat = ctrl.torque(d)
    ctrl._flat_joints = False
    try:
        general = ctrl.torque(d)
    finally:
        ctrl._flat_joints = True
    np.testing.assert_allclose(flat, general, rtol=1e-9, atol=1e-9)
    assert np.abs(flat - ctrl._tau).max() > 1.0   # the hold does push back on the offset
    # The PD fallback after a failed solve, likewise.
    ctrl._fallback, ctrl._fallback_target = True, (d.qpos + 0.02, d.qvel * 0.5)
    ctrl._fallback_target[0][3:7] = d.qpos[3:7]  # keep the root quaternion a unit one
    flat = ctrl.torque(d)
    ctrl._flat_joints = False
    try:
        general = ctrl.torque(d)
    finally:
        ctrl._flat_joints, ctrl._fallback = True, False
    np.testing.assert_allclose(flat, general, rtol=1e-9, atol=1e-9)


def test_standing_under_a_side_push_without_falling(humanoid_xml):
    tracker, _ = _track(humanoid_xml, _standing(), "balance", 70,
                        push=(np.array([150.0, 0.0, 0.0]), 30, 36))
    assert tracker.falls == 0


def _moved_aside(xml, config, metres=0.12, frames=20):
    """A standing tracker whose simulated body is moved ``metres`` along x after 10 frames (a
    walker that stepped off its path), run ``frames`` frames in all."""
    tracker, _ = _track(xml, _standing(), "balance", 10, config=config)
    tracker.data.qpos[0] += metres
    mujoco.mj_forward(tracker.model, tracker.data)
    for _ in range(frames - 10):
        tracker.step()
    return tracker


def test_the_balance_mode_follows_a_walker_that_stands_off_its_path(humanoid_xml):
    tracker = _moved_aside(humanoid_xml, BalanceConfig(solve_timeout_s=10.0))
    follow = tracker.follow_offsets
    assert np.abs(follow[:10]).max() < 0.005      # standing where the reference stands
    # Rate 1: the reference moves to where the standing feet are, and stays with them.
    assert follow[-1, 0] == pytest.approx(0.12, abs=0.02)
    assert abs(follow[-1, 1]) < 0.02 and follow[-1, 2] == 0.0
    bt = tracker.controller
    t = tracker.time
    moved, given = bt.reference_at(t), bt._reference.at(t)
    np.testing.assert_allclose(moved.qpos[:2] - given.qpos[:2], bt.follow[:2])
    np.testing.assert_allclose(moved.foot_pos[:, :2] - given.foot_pos[:, :2],
                               np.broadcast_to(bt.follow[:2], given.foot_pos[:, :2].shape))
    result = tracker.run()
    assert result.follow.shape == (result.physics.num_frames, 3)


def test_every_solve_records_the_capture_error_and_steps_count_against_their_limit(
        humanoid_xml):
    walk = make_walk(seconds=1.5)
    tracker, _ = _track(humanoid_xml, walk, "balance", 40)
    st = tracker.controller.stats
    assert len(st.capture_errors) == st.solves
    errors = st.capture_errors.values()
    assert st.capture_errors.exact and len(errors) == st.solves
    assert np.all((0.0 <= errors) & (errors < 1.0))
    assert errors.min() < 0.01                    # started on the reference's state
    assert st.steps > 0                           # it swings its feet
    # A step limit of a tenth of a millimetre: nearly every capture-point step reaches it.
    tight = BalanceConfig(solve_timeout_s=10.0, step_limit=1e-4)
    tracker, _ = _track(humanoid_xml, walk, "balance", 40, config=tight)
    st_tight = tracker.controller.stats
    assert st_tight.steps_at_limit >= 0.9 * st_tight.steps
    assert st.steps_at_limit < 0.5 * st.steps     # the default limit (0.8 m) cuts fewer short
    # The centre of mass's feedback: one demand per solve, judged against the config's limit.
    assert len(st.com_demands) == st.solves and st.com_limit == BalanceConfig().com_feedback_limit
    assert st.feedback_held_fraction < 0.5
    held = BalanceConfig(solve_timeout_s=10.0, com_feedback_limit=1e-6)
    tracker, _ = _track(humanoid_xml, walk, "balance", 40, config=held)
    assert tracker.controller.stats.feedback_held_fraction > 0.9


def test_not_following_the_stance_pulls_the_walker_back_onto_its_path(humanoid_xml):
    tracker = _moved_aside(humanoid_xml, BalanceConfig(solve_timeout_s=10.0,
                                                       follow_stance=False), frames=40)
    assert not tracker.follow_offsets.any()
    assert tracker.data.qpos[0] < tracker._q_ref[0] + 0.09    # on its way back


def test_the_follow_rate_must_be_a_fraction():
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="follow_rate"):
            BalanceConfig(follow_rate=bad)


def test_solver_failures_fall_back_to_pd_with_a_warning_and_are_counted(humanoid_xml, caplog):
    # Every solve "times out": the controller must keep stepping on its PD fallback.
    with caplog.at_level(logging.WARNING, logger="physics.balance"):
        tracker, _ = _track(humanoid_xml, _standing(1.0), "balance", 10,
                            config=BalanceConfig(solve_timeout_s=0.0))
    st = tracker.controller.stats
    # Every solve with contacts to solve for (without, there is no program: the body is in the
    # air, here hopping on the PD fallback) failed, and on a time-out.
    assert st.failures == st.contact_solves > 0 and st.timeouts == st.failures
    assert "PD step instead" in caplog.text
    assert np.all(np.isfinite(tracker.data.qpos))


class _Live:
    """A Motion handed over one pose at a time, as a generator streams them."""

    def __init__(self, motion):
        self.motion, self.skeleton, self.fps, self.t = motion, motion.skeleton, motion.fps, 0

    def step(self):
        self.t = min(self.t + 1, self.motion.num_frames - 1)
        return self.motion.frame(self.t)


def test_a_live_stream_is_tracked_through_the_stream_reference(humanoid_xml):
    walk = make_walk(seconds=1.0)
    tracker, root_wrench = _track(humanoid_xml, walk, "balance", 12, reference=_Live(walk))
    assert tracker.controller._stream is not None
    assert tracker.controller.stats.solves > 0 and root_wrench == 0.0


def test_a_live_stream_resets_a_fallen_walker_where_it_follows_it_once(humanoid_xml):
    stand = _standing()
    tracker, _ = _track(humanoid_xml, stand, "balance", 10, reference=_Live(stand))
    tracker.data.qpos[0] += 0.12                       # stepped off its path ...
    mujoco.mj_forward(tracker.model, tracker.data)
    for _ in range(10):
        tracker.step()
    follow = tracker.controller.follow.copy()
    assert follow[0] > 0.08 and tracker.falls == 0     # ... and followed there
    tracker.data.qpos[2] = 0.3                         # then knocked over, on its side
    tracker.data.qpos[3:7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0]
    mujoco.mj_forward(tracker.model, tracker.data)
    tracker.step()
    assert tracker.falls == 1
    # Reset onto the reference moved by the following once (twice, it fell again at once and
    # the gap doubled at every reset), its feet on the floor.
    moved = tracker.data.qpos[:2] - tracker._q_ref[:2]
    np.testing.assert_allclose(moved, tracker.controller.follow[:2], atol=0.01)
    assert tracker._lowest_sole(tracker.data) > -0.01
    for _ in range(10):
        tracker.step()
    assert tracker.falls == 1


def test_a_stream_that_runs_ahead_is_differentiated_across_the_present_frame(humanoid_xml):
    model, feet, qpos, fps = walk_on(humanoid_xml, 2.0)
    unplanted = RepairConfig(plant_feet=False, com_shift=False)
    plain, ahead = (StreamReference(model, fps, feet, unplanted),
                    StreamReference(model, fps, feet, unplanted))
    whole = MotionReference(model, qpos, fps, feet, unplanted)
    n = 3
    for i in range(20):
        plain.push(i / fps, qpos[i], qpos[i + 1])
        ahead.push(i / fps, qpos[i], qpos[i + 1], [qpos[i + 2 + k] for k in range(n)])
    t = 20 / fps           # the end of the present frame (qpos[20])
    # Seen ahead, the present frame's velocity is the whole take's central difference; without,
    # a one-sided one.
    err_ahead = np.abs(ahead.at(t).qvel - whole.at(t).qvel).max()
    err_plain = np.abs(plain.at(t).qvel - whole.at(t).qvel).max()
    assert err_ahead < 1e-9 < err_plain


def test_the_tracker_takes_frames_ahead_once_each_and_simulates_them_in_turn(humanoid_xml):
    walk = make_walk(seconds=1.5)

    def run(lookahead):
        live = _Live(walk)
        cfg = TrackerConfig(mode="balance",
                            balance=BalanceConfig(solve_timeout_s=10.0,
                                                  stream_lookahead=lookahead))
        tracker = Tracker(humanoid_xml, live, cfg)
        targets = []
        for _ in range(15):
            tracker.step()
            targets.append(tracker._q_ref.copy())
        return tracker, live, targets

    tracker, live, targets = run(2)
    assert live.t == 1 + 15 + 2            # the first pair, 15 frames, 2 ahead: each taken once
    _, _, plain = run(0)
    # The frames simulated are the stream's, in order, whatever was taken ahead.
    np.testing.assert_allclose(np.array(targets), np.array(plain), atol=1e-12)
    with pytest.raises(ValueError, match="stream_lookahead"):
        BalanceConfig(stream_lookahead=-1)


def test_controller_refuses_a_model_without_a_free_root():
    m = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint type='hinge'/><geom size='0.1'/></body>"
        "</worldbody></mujoco>")
    with pytest.raises(ValueError, match="free joint"):
        BalanceController(m, [1])


@pytest.mark.corpus
def test_recorded_walk_balance_outlasts_pd(shared_data):
    from walknet.bvh import read_bvh

    take = read_bvh(shared_data / "bandai" / "dataset-1" / "dataset-1_walk_normal_001.bvh.gz")
    short = take.slice(0, 60)                                      # 2 s
    from physics.mjcf import MODELS_DIR

    xml = str(MODELS_DIR / "bandai.xml")
    pd, _ = _track(xml, short, "pd", 59)
    bal, root_wrench = _track(xml, short, "balance", 59)
    assert root_wrench == 0.0
    first = lambda t: t.fall_times[0] if t.fall_times else np.inf  # noqa: E731
    assert first(bal) > first(pd)


def test_com_shift_moves_the_pelvis_until_the_feet_can_give_the_centre_of_pressure(humanoid_xml):
    from physics.centroidal import CopShiftConfig, lipm_cop, outside

    model, feet, qpos, fps = walk_on(humanoid_xml, 2.0)
    plain = MotionReference(model, qpos, fps, feet, RepairConfig(com_shift=False))
    shifted = MotionReference(model, qpos, fps, feet)           # on by default

    def beyond(ref):
        """Mean distance (m) of the needed centre of pressure outside the touching soles."""
        sup = ref.supports(ref.repair.com_shift_config.touch_height)
        cop = lipm_cop(ref.com, ref.com_acc)
        return np.nanmean([outside(p, s) for p, s in zip(cop, sup)])

    # The synthetic walk is not a dynamic one: its centre of pressure strays far off its feet.
    assert beyond(plain) > 0.05
    assert beyond(shifted) < 0.2 * beyond(plain)
    assert np.all(plain.com_shift == 0)
    assert 0 < np.abs(shifted.com_shift).max() <= CopShiftConfig().max_shift
    # The pelvis moved by the shift, in the floor plane only; the planted feet stayed put.
    np.testing.assert_allclose(shifted.qpos[:, :2] - plain.qpos[:, :2], shifted.com_shift,
                               atol=1e-12)
    np.testing.assert_allclose(shifted.qpos[:, 2:7], plain.qpos[:, 2:7], atol=1e-12)
    moved = np.linalg.norm(shifted.foot_pos - plain.foot_pos, axis=-1)[plain._planted]
    # A straight stance leg reaches less; two IK steps hold feet to millimetres, not microns.
    assert np.median(moved) < 0.005 and moved.max() < 0.02
    # The re-planning's own settings come with the repair's.
    small = MotionReference(model, qpos, fps, feet,
                            RepairConfig(com_shift_config=CopShiftConfig(max_shift=0.002)))
    assert np.abs(small.com_shift).max() < 0.004      # the pelvis moves further than the CoM
    assert beyond(small) > beyond(shifted)
