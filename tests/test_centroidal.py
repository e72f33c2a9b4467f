"""Centre-of-mass re-planning (physics/centroidal.py) as a specification.

The linear inverted pendulum's centre of pressure, the support polygon under the soles, the
least shift that brings the centre of pressure inside it, and the repair on a whole balance
reference: the feet stay put, the pelvis moves by a few millimetres, and the centre of pressure
the reference asks for is inside the feet where it was not.
"""
from __future__ import annotations

import numpy as np
import pytest

from physics.centroidal import (GRAVITY, CopShiftConfig, cop_shift, gradient_matrix, lipm_cop,
                                outside, support_check, support_halfspaces)

SQUARE = np.array([[0.0, 0.0], [0.2, 0.0], [0.2, 0.1], [0.0, 0.1]])


def test_a_resting_pendulum_presses_under_its_centre_of_mass_and_accelerating_moves_it_back():
    com = np.array([[0.1, 0.2, 0.9], [0.1, 0.2, 0.9]])
    acc = np.array([[0.0, 0.0, 0.0], [GRAVITY / 9.0, -GRAVITY / 3.0, 0.0]])
    np.testing.assert_allclose(lipm_cop(com, acc), [[0.1, 0.2], [0.0, 0.5]], atol=1e-12)


def test_support_is_the_hull_of_the_touching_corners_shrunk_by_the_margin():
    A, b = support_halfspaces(SQUARE, margin=0.01)
    assert outside(np.array([0.1, 0.05]), (A, b)) == 0.0
    assert outside(np.array([0.195, 0.05]), (A, b)) == pytest.approx(0.005)
    assert outside(np.array([0.1, 0.3]), (A, b)) == pytest.approx(0.21)
    # A narrow polygon shrinks by at most half its width: it keeps an inside.
    narrow = SQUARE * [1.0, 0.1]
    An, bn = support_halfspaces(narrow, margin=0.05)
    assert outside(np.array([0.1, 0.005]), (An, bn)) == pytest.approx(0.0, abs=1e-12)
    # One edge of a box, or a single point, is no polygon.
    assert support_halfspaces(SQUARE[:2], 0.0) is None
    assert support_halfspaces(np.array([[0, 0], [0.1, 0], [0.2, 0]]), 0.0) is None
    assert np.isnan(outside(np.zeros(2), None))


def _box_corners(lift_two: bool = False, up: float = 0.0) -> np.ndarray:
    """(4, 3) corners of a 20 x 10 cm sole ``up`` m above the floor; ``lift_two``: its front edge
    5 cm higher (the sole stands on its back edge)."""
    c = np.column_stack([SQUARE, np.full(4, up)])
    if lift_two:
        c[1:3, 2] += 0.05
    return c


def test_support_check_counts_edges_and_measures_the_centre_of_pressure_outside_the_soles():
    corners = np.stack([_box_corners(), _box_corners(), _box_corners(lift_two=True),
                        _box_corners(up=0.3)])
    cop = np.array([[0.1, 0.05], [0.25, 0.05], [0.1, 0.05], [5.0, 5.0]])
    planted = np.array([True, True, True, False])     # the last frame is a flight
    check = support_check(cop, corners, planted, touch_height=0.015)
    assert check.frames == 3
    assert check.unsupported == pytest.approx(1 / 3)  # the sole on its edge
    assert check.cop_out_cm == pytest.approx(2.5)     # 0 inside, 5 cm beyond the front edge
    assert check.cop_out_p95_cm == pytest.approx(4.75)


def test_support_check_of_no_planted_frame_is_undecided_and_bad_shapes_are_refused():
    check = support_check(np.zeros((2, 2)), np.stack([_box_corners()] * 2), np.zeros(2, bool),
                          0.015)
    assert check.frames == 0 and np.isnan(check.unsupported) and np.isnan(check.cop_out_cm)
    with pytest.raises(ValueError, match="support_check needs"):
        support_check(np.zeros((3, 2)), np.stack([_box_corners()] * 2), np.ones(2, bool), 0.015)
    with pytest.raises(ValueError, match="touch_height"):
        support_check(np.zeros((2, 2)), np.stack([_box_corners()] * 2), np.ones(2, bool), -1.0)


def test_gradient_matrix_is_numpys_gradient():
    x = np.random.default_rng(0).normal(size=(17, 2))
    G = gradient_matrix(17, 30.0)
    np.testing.assert_allclose(G @ x, np.gradient(x, 1 / 30.0, axis=0), atol=1e-9)


def _pendulum_case(T=60, kick=0.08):
    """A centre of mass standing over SQUARE, whose centre of pressure leaves the square by
    ``kick`` m for three frames in the middle (a sharp acceleration)."""
    cop = np.tile([0.1, 0.05], (T, 1)).astype(float)
    cop[T // 2 - 1:T // 2 + 2, 0] += 0.1 + kick
    height = np.full(T, 0.9)
    supports = [support_halfspaces(SQUARE, 0.01)] * T
    return cop, height, supports


def test_the_shift_brings_the_centre_of_pressure_inside_and_stays_small():
    cop, height, supports = _pendulum_case()
    fps = 30.0
    d = cop_shift(cop, height, supports, fps)
    D = gradient_matrix(len(cop), fps) @ gradient_matrix(len(cop), fps)
    moved = cop + d - (height / GRAVITY)[:, None] * (D @ d)
    before = np.array([outside(p, s) for p, s in zip(cop, supports)])
    after = np.array([outside(p, s) for p, s in zip(moved, supports)])
    assert before.max() > 0.07
    assert after.max() < 0.002
    # An 8 cm excursion of the centre of pressure costs the centre of mass millimetres.
    assert 0.0 < np.abs(d).max() < 0.01


def test_no_shift_where_the_centre_of_pressure_is_already_inside_or_unsupported():
    cop, height, supports = _pendulum_case(kick=-0.15)     # stays 4 cm inside the square
    np.testing.assert_allclose(cop_shift(cop, height, supports, 30.0), 0.0, atol=1e-4)
    cop, height, _ = _pendulum_case()
    np.testing.assert_array_equal(cop_shift(cop, height, [None] * len(cop), 30.0), 0.0)


def test_the_shift_is_bounded_by_max_shift():
    cop, height, supports = _pendulum_case()
    cop[:, 0] += 0.2                                       # 12 cm off the foot, every frame
    d = cop_shift(cop, height, supports, 30.0, CopShiftConfig(max_shift=0.05))
    assert np.abs(d).max() == pytest.approx(0.05, abs=1e-3)


def test_a_failed_solve_leaves_the_centre_of_mass_alone_and_says_so(monkeypatch, caplog):
    import physics.centroidal as centroidal

    class FailingSolver:                                   # what OSQP gives up with
        def __init__(self, *args, **kwargs):
            pass

        def __call__(self, **kwargs):
            return {"x": np.full(3 * 60, 0.3)}

        def stats(self):
            return {"return_status": "maximum iterations reached"}

    monkeypatch.setattr(centroidal.ca, "conic", FailingSolver)
    cop, height, supports = _pendulum_case()
    with caplog.at_level("WARNING", logger="physics.centroidal"):
        d = cop_shift(cop, height, supports, 30.0)
    np.testing.assert_array_equal(d, 0.0)
    assert "re-planning failed (OSQP: maximum iterations reached)" in caplog.text


def test_non_finite_input_is_refused():
    cop, height, supports = _pendulum_case()
    cop[5] = np.nan
    with pytest.raises(ValueError, match="finite"):
        cop_shift(cop, height, supports, 30.0)


def test_config_refuses_negative_or_nan_values():
    with pytest.raises(ValueError, match="margin"):
        CopShiftConfig(margin=-0.01)
    with pytest.raises(ValueError, match="w_acc"):
        CopShiftConfig(w_acc=float("nan"))
