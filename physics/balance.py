"""Balance-aware tracking: each control step, a quadratic program chooses joint torques.

The program (after da Silva et al. 2008, Macchietto et al. 2009) is over the generalised
accelerations ``a`` (nv) and the coefficients ``lam`` >= 0 of a linearised friction cone (a pyramid
of ``sides`` edges) at every contact the character actually has with the floor (MuJoCo's contact
list at that instant). Torques are not variables of their own: the actuated rows of the equations
of motion give them from ``a`` and ``lam``, and the six unactuated rows of the floating base are
the only equality constraints, so no wrench is ever applied to the root::

    M a + h = S' tau + G lam,      G = sum_c Jc' B_c          (c: contact points, B_c: cone edges)
    rows 0..5:   M_u a - G_u lam = -h_u
    tau        = M_a a + h_a - G_a lam        (clipped to +-torque_max)

The objective is a weighted sum of squares:

* joint tracking: ``a`` towards the reference acceleration, PD-corrected towards the reference
  pose and velocity (root orientation and position included, with their own gains); a leg's
  joints count less than its foot's task;
* stance: every contact point of a standing foot accelerates so as to cancel its slip (the foot
  stays where it touches; a point that lifts off leaves the contact set). A foot stands when it
  touches and the reference plants it; a foot the reference swings carries nothing in the plan;
* swing feet: the foot's pose follows the reference's, lifted where the reference skims or
  slides over the floor (:mod:`physics.repair`) and moved by capture-point stepping
  (:func:`step_offset`) so the walker lands where its momentum needs a foot;
* centroidal motion: the total contact force moves the centre of mass as the reference's does
  (``m a_com = sum f + m g``, exact by Newton), and the contact moments damp the angular momentum
  about the centre of mass;
* small regularisers on torques, forces and accelerations.

:mod:`physics.qp` condenses it onto ``lam`` and solves it with casadi (a solver built once per
contact count, warm-started). Between solves (the QP runs at ``control_hz``, the physics faster)
a low-level servo holds the plan: the QP torque plus a PD on the difference between the state and
the one the QP's accelerations predict. A failed solve (degenerate, solver failure, time-out,
non-finite result) is counted, logged, and that control period falls back to a PD step.

:class:`BalanceTracking` is the ``"balance"`` mode of :class:`physics.tracking.Tracker`; the
reference states it follows, repaired, come from :mod:`physics.reference` (after the tracker's
stance anchoring, :mod:`physics.anchor`). It follows its stance: each frame the reference is
moved in the floor plane to where the simulated standing feet are relative to the reference's
(``BalanceConfig.follow_stance``), so the walker is tracked relative to the foot it stands on and
its path error is reported (``TrackResult.follow``) instead of pulled back onto the path.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import mujoco
import numpy as np

from physics.qp import CondensedQP, QPResult
from physics.records import Samples
from physics.reference import MotionReference, ReferenceState, StreamReference
from physics.repair import RepairConfig, foot_bodies, leg_dofs, planted_feet, swing_lift

log = logging.getLogger(__name__)

MAX_STREAM_LOOKAHEAD = 30   # frames (1 s at 30 fps): BalanceConfig.stream_lookahead's bound


@dataclass
class BalanceConfig:
    """Gains (1/s^2, 1/s), weights (relative, squared-error) and solver settings.

    Gains are on accelerations, so they do not depend on the character's mass.
    """

    # QP rate. 50 Hz with servo (200, 30) is 1.5x faster and as good on recorded walks, but on
    # the generated walks it falls far sooner (bench_balance.py --generated --hz 50/200/30).
    # Re-measured December 23 (tracking_table_balance50.txt's top run): recorded walks 22 of 22,
    # MPJPE 3.7 cm either way, 1.26x faster (5.4x real time against 4.3x); generated walks in
    # 20 s 152 falls against 122.
    # Faster buys nothing: the 26 generated walks fell 187 times at 100 Hz, 190 at 150 and 187
    # at 300 (a solve every physics step).
    control_hz: float = 100.0
    # Joint tracking (actuated dofs).
    joint_kp: float = 164.382021
    joint_kd: float = 10.0
    w_joint: float = 1.0
    w_toe: float = 63.917266
    swing_leg_scale: float = 0.119209   # joint weight of a swinging leg, relative
    stance_leg_scale: float = 0.615431  # and of a standing one
    # Root (free joint) tracking: position in the world, orientation.
    root_pos_kp: float = 27.043992
    root_pos_kd: float = 11.254636
    # The root's height on stiffer gains of its own (kp 100, kd 20, December 22): the 26
    # generated walks fell 160 times in 20 s (188 as set) and 565 in 60 s (604), the 617
    # recorded walking takes 5 times (8), but the 22 recorded walks from nine start frames 5
    # (3), pushes 124 of 132 survived (126) and the capture point was further off (a median 5.9
    # against 3.9 cm on half of them): not kept.
    root_rot_kp: float = 655.729219
    root_rot_kd: float = 52.531079
    w_root_pos: float = 20.0
    w_root_rot: float = 1.0
    # Centre of mass and angular momentum. The gains of the capture-point control law instead
    # (Englsberger et al. 2011; kp = omega k, kd = omega + k at omega 3.3 1/s), k = 2 and 3:
    # the 26 generated walks of bench_balance.py --generated fell 176 and 170 times against 187,
    # within the fall counts' noise, and the capture point stayed no nearer the reference's
    # (nearer in 8 and 12 of 26 walks).
    # Also measured on those 26 walks (188 falls, 8 without one, as set): no centre-of-mass
    # position gain (com_kp 0) 189 falls; the root's position gain 5 instead of 27, 191; the
    # vertical centre-of-mass row weighted 2 and 4 times as much (w_com and com_horizontal
    # traded), 175 and 171, the capture point no nearer (in 14 and 12 of 26 walks).
    com_kp: float = 5.868155
    com_kd: float = 14.739717
    w_com: float = 10.798297
    # Horizontal centre-of-mass rows weigh com_horizontal times the vertical one, and a swing
    # foot may land up to step_limit m from the reference's landing point. Measured before the
    # planting repair (RepairConfig.plant_feet) on the 22 recorded Bandai walks of
    # benchmarks/results/tracking_table.txt: 5 and 0.8 left 15 walks without a fall (14 falls,
    # pushes survived 24 of 44) where 1 and 0.3 left 8 (38 falls, 36 of them path drift; pushes
    # 10 of 44): the walker comes back onto the reference's path instead of drifting off it
    # sideways. Tracked from three start frames each: 40 of 66 runs without a fall against 23,
    # 41 falls against 114. 3-5 with 0.5-1.2 measured alike; 8, or 1.5 for the step gain, worse;
    # stiffer CoM or root gains no better beyond the runs' noise. The generated walks of
    # bench_balance.py --generated did not change (2 of 26 without a fall against 1; 1,112
    # falls against 1,103).
    com_horizontal: float = 5.0
    # The centre of mass's feedback acceleration held to com_feedback_limit m/s^2 in the floor
    # plane (com_feedback; inf: unlimited, as before December 22). Why: a walker far off its
    # reference (generated walks at the corners of the descriptor space, the capture point
    # 20-50 cm off) was asked for 5 m/s^2 and more, which its feet cannot give (that needs the
    # centre of pressure half a metre from the centre of mass); the QP made it up by throwing
    # the trunk sideways and lunging, until the pose deviation counted as a fall. Held, the
    # error is left to the capture-point step. Measured (December 22) with the noslip pass: the
    # 26 generated walks of bench_balance.py --generated fell 387 times in 60 s at 4 (422
    # unlimited; fewer falls in 12 walks, more in 5), 385 at 2 (15 and 5), 421 at 8; 20 s: 123
    # at 4 and 125 at 1 (136). The 22 recorded walks of tracking_table.txt from start frames 0,
    # 7 and 15: at 4, 64 of 66 runs without a fall either way, pushes 128 of 132 survived
    # (124), the starts' MPJPE medians 3.6-4.7 cm (3.5-4.7); at 2, pushes 124 and MPJPE 3.9-6.4
    # cm, the capture point further off (a median 8.4 against 5.2 cm on half of them).
    # Also measured and not kept: the upper body's joints (neither a leg's, a toe's nor the
    # root's) weighted 5 and 0.3 times w_joint, generated walks 141 and 134 falls in 20 s (136),
    # 0.3: 414 in 60 s (422). The cost: fed live (tracking_table_live.txt), walk sad_001 falls
    # at 3.4 s at 4 and at 3, not at 6 or unlimited. 6 (com_feedback_limit6.txt) gave the
    # generated walks' gain back (418 falls in 60 s, 5 of 26 up against 6), so 4 stays.
    com_feedback_limit: float = 4.0
    angmom_kd: float = 5.0
    w_angmom: float = 0.183326
    # Stance contacts: acceleration that cancels slip. Stiffer (December 22, with the noslip
    # pass), on the 22 recorded walks of tracking_table.txt from frame 0: slip_kd 10 slid 4.4
    # cm/s against 4.7 with MPJPE median 3.8 cm against 3.6 (30: 4.2 cm), all 22 without a fall
    # either way; the 26 generated walks (20 s) fell 138 times against 136. Not kept.
    slip_kd: float = 1.241903
    w_contact: float = 24.19997
    # Swing feet: world pose of the foot body. The position gain decides whether a capture-point
    # step lands where it is aimed: at 100 the swing foot of a walker drifting sideways landed
    # 30-50 cm short of its target, step after step, until it fell. On the 22 recorded walks of
    # tracking_table.txt from nine start frames each (bench_balance_settings.py), 150 left 183
    # of 198 runs without a fall (18 falls) against 165 (39), the pushes from starts 0, 7 and 15
    # survived 119 of 132 against 93, and the 26 generated walks of bench_balance.py --generated
    # fell 187 times against 219; 125 and 200 measured alike (60 of 66 runs from starts 0, 7,
    # 15), 175 and 300 worse (57, 52), critical damping (foot_kd 24.5) no better (58).
    foot_kp: float = 150.0
    foot_rot_kp: float = 100.0
    foot_kd: float = 28.480072
    w_foot: float = 7.022919
    # Orientation of a foot that touches. With the body's contact stiffness on the soles
    # (solref 0.01 s) the simulated box feet touched the floor at one or two corners in 60-93%
    # of the solves even on recorded walks (a single corner in 23-69%), so the centre of
    # pressure had a point or a line to move on; in the stance before the first recorded fall
    # (turn-right feminine) it was one corner throughout while the capture-point error grew.
    # Holding the stance foot harder to its (flattened) reference orientation (w_foot_stance 8)
    # did not help: the 26 generated walks fell 195 times against 187, the capture point nearer
    # in 13 of 26. Softer soles did (HumanoidConfig.sole_timeconst, physics/mjcf.py): at 0.03 s
    # the recorded walk_normal stands on one corner in 8% of its solves instead of 36% and on
    # four or more in 43% instead of 17% (0.04 s), and the 22 recorded walks of
    # tracking_table.txt from start frames 0, 7 and 15 ran 64 of 66 times without a fall
    # against 61, 126 of 132 pushes survived against 119, the capture point nearer in 17 of 22
    # walks (p = 0.003); the generated walks: 188 falls, 8 of 26 without one (5 before), the
    # capture point nearer in 18 of 26 (p = 0.12). 0.02 s: generated 186 falls; 0.04 s:
    # recorded 21 of 22 from start 0 (22 at 0.03), generated 182 falls, p = 0.006, the deepest
    # sole 1.0 cm into the floor.
    # Its yaw left free (only the tilt rows; a standing foot cannot turn about the vertical
    # without slipping, and the first traced recorded fall began with a reference foot pivoting
    # at 1.7 m/s of sole speed): 610 of the 617 walking takes without a fall against 609, 7 falls
    # against 8, other takes falling (all_walks_balance.txt's harness). Not kept.
    w_foot_stance: float = 1.598387
    swing_contacts_support: bool = False
    # Where the swing foot lands: the reference's landing point moved by the divergent component of
    # motion's error (capture-point stepping, see step_offset), at most step_limit metres;
    # time_to_land_s when the reference does not say when the foot lands. Measured on the 26
    # generated walks of bench_balance.py --generated (20 s; 187 falls as set here): without
    # stepping (step_gain 0) they fell 429 times. In the 0.6 s before a fall the capture-point error
    # is 0.3-0.5 m and the step asked for reaches step_limit in 50-60% of the solves (elsewhere
    # 0-31%), and on the recorded walk that falls first (turn-right feminine) the error grows from
    # 0.10 to 0.53 m over one 0.5 s stance while the swing foot, aimed 0.45 m off, never lands. None
    # of these changes helped: step_gain 1.0 / 1.6 (179 / 254 falls), step_limit 1.2 (225),
    # com_horizontal 3 / 10 (183 / 229), w_angmom 1 (233), joint_kp 100 (201),
    # swing_contacts_support (282); a touching swing foot counted as standing while the
    # capture-point error exceeds 0.15 m (196); the reference's clock run faster or slower with the
    # error along its direction of travel, its velocities scaled to match (time warping: 179 at 0.3
    # s^-1 per m/s of error, 206 at 1). Over all 617 walking takes (December 23,
    # all_walks_balance.txt): 1.0 left 610 without a fall against 613, although on the turning
    # take that falls first (walk-turn-left youthful_002) every step at 1.2 overshoots, the
    # capture point's sideways error at each stance's start going 3, -14, +21, -31 cm.
    step_gain: float = 1.2
    # The gain of the step's sideways part alone (across the reference root's heading; nan:
    # step_gain's). Tried because the turning take traced above sways wider step by step (the
    # simulated feet 55-65 cm further apart than the reference's, the stance following jumping
    # by that much at each stance change), and on the linear pendulum a sideways gain of 1.0
    # would cancel the error in one step. Over all 617 walking takes (December 24,
    # all_walks_balance.txt): 0.9, 1.0, 1.4 and 1.6 left 560, 603, 602 and 515 without a fall
    # against 613 at step_gain's 1.2, so the sideways gain has a sharp optimum at 1.2 and the
    # four takes that fall there fall for another reason (a swing foot that never lands).
    step_gain_lateral: float = math.nan
    # step_drift > 0 lands the foot further still, to steer the walker back onto the path; with
    # follow_stance the path follows the walker, and 0 measured better than the 0.221594 tuned
    # before it (measured with foot_kp 100): on the 22 recorded walks from nine start frames
    # each, 165 of 198 runs without a fall against 151, 39 falls against 48, the starts' MPJPE
    # medians 5.4-7.2 cm against 7.3-9.9; pushes 93 of 132 survived either way; generated walks
    # 219 falls against 220. With foot_kp 150: 183 of 198 against 135, 18 falls against 74,
    # pushes 119 of 132 against 84 (balance_settings.txt).
    step_drift: float = 0.0
    # Over every walking take of the corpus (617, tracked whole from frame 0; all_walks_balance.txt)
    # 8 fall; in the first one traced (walk-turn-right masculine_006) the swing foot, aimed up to
    # 0.6 m off, hovered 1-3 cm above the floor with the leg straight until the fall. Shortening
    # each capture-point step to the leg's reach from where the hip will be at touchdown (hip to
    # ankle, knee straight) fixed 6 of the 8 and broke 6 others: 609 of 617 either way (8 falls).
    # From the current hip instead of the one at touchdown, 285 of the first 302 (298 as set).
    step_limit: float = 0.8
    time_to_land_s: float = 0.25
    # Regularisers.
    w_torque: float = 1e-5
    w_force: float = 1e-6
    w_acc: float = 1e-4
    # Contact model used by the QP (the simulator's own friction should be at least this).
    friction: float = 0.8
    sides: int = 4
    max_contacts: int = 16
    force_max: float = 5000.0   # N per cone edge
    torque_max: float = 400.0   # N m per dof
    # Low-level servo between solves (acceleration gains, scaled by the mass matrix diagonal).
    servo_kp: float = 100.0
    servo_kd: float = 20.0
    # Fallback PD (acceleration gains, scaled like the servo) when a solve fails.
    fallback_kp: float = 400.0
    fallback_kd: float = 40.0
    # Follow the stance: the reference is moved in the floor plane towards where the simulated
    # standing feet are relative to the reference's (follow_rate of the gap closed per frame),
    # so a walker whose capture-point steps put it a few centimetres off the path walks on
    # from where it stands instead of being pulled back onto the path (and counted as a path
    # drift fall at 0.5 m). The offset is reported (TrackResult.follow). On the 22 recorded
    # walks from three start frames (bench_balance_settings.py), with stance anchoring: 53 of 66
    # runs without a fall at rate 1 (13 falls, 1 path drift; pushes 93 of 132 survived), 46 at
    # 0.3 (21 falls, 11 drift), 47 without following (26 falls, 22 drift; pushes 70 of 132);
    # the 26 generated walks of bench_balance.py --generated fell 220, 227 and 269 times
    # (all with step_drift 0.221594, before it became 0). The price is the path: per recorded
    # take the walker strays up to 0.1-6 m from the input's (tracking_table.txt's follow
    # column). Landing the swing foot back towards the path by 0.03 or 0.2 of that error
    # per step measured worse: 49 and 24 of the 66 runs without a fall, 232 and 368 falls.
    # Following the mean of the gaps each foot left when it last stood instead (a stride's
    # follow, which cancels the alternating step-width error of a walker swaying from side to
    # side, traced on the turning takes that fall): 608 of the 617 walking takes to their end
    # without a fall against 613, MPJPE medians 6.7 cm against 5.8-5.9 (December 23; not kept).
    follow_stance: bool = True
    follow_rate: float = 1.0
    # A live stream's frames the controller takes ahead of the one simulated (Tracker.peek):
    # its reference then differentiates across the present frame and sees landings coming, and
    # the stream runs that many frames ahead of the figure. Only for a stream that can run
    # ahead (a generator: walknet track --generate takes 2); one that hands over the frame it
    # made this frame (the viewer's) would repeat it. Fed live (with foot_kp 100), the 22
    # recorded walks of tracking_table.txt fell 11, 10, 8, 10 and 12 times at 0, 1, 2, 4 and 8
    # frames (14, 16, 17, 17 and 16 of 22 without a fall), the 26 generated walks of
    # bench_balance.py --generated 342, 264, 269, 239 and 257 times; with foot_kp 150, at 0
    # and 2 frames: recorded 8 and 1 falls (16 and 21 of 22), generated 300 and 244.
    stream_lookahead: int = 0
    solver: str = "daqp"
    solve_timeout_s: float = 0.05
    # BLAS threads for the whole process (see limit_blas_threads); None leaves BLAS alone.
    blas_threads: int | None = 1

    def __post_init__(self):
        if not (self.control_hz > 0 and math.isfinite(self.control_hz)):
            raise ValueError(f"control_hz must be positive, got {self.control_hz}")
        if self.sides < 3:
            raise ValueError(f"a friction pyramid needs at least 3 sides, got {self.sides}")
        if not (isinstance(self.stream_lookahead, int)
                and 0 <= self.stream_lookahead <= MAX_STREAM_LOOKAHEAD):
            raise ValueError(f"stream_lookahead must be an integer number of frames in "
                             f"[0, {MAX_STREAM_LOOKAHEAD}], "
                             f"got {self.stream_lookahead!r}")
        if not 0 < self.friction:
            raise ValueError(f"friction must be positive, got {self.friction}")
        if self.max_contacts < 1:
            raise ValueError(f"max_contacts must be at least 1, got {self.max_contacts}")
        if not self.com_feedback_limit > 0:      # inf allowed: unlimited
            raise ValueError(f"com_feedback_limit must be positive (m/s^2; inf: no limit), "
                             f"got {self.com_feedback_limit}")
        if not 0 < self.follow_rate <= 1:
            raise ValueError(f"follow_rate must be in (0, 1], got {self.follow_rate}")
        g = self.step_gain_lateral
        if not (math.isnan(g) or (math.isfinite(g) and g >= 0)):
            raise ValueError(f"step_gain_lateral must be a finite number >= 0 (nan: step_gain's), "
                             f"got {g}")


@dataclass
class BalanceStats:
    """Counters of a controller's solves (for reports and the fallback policy)."""

    solves: int = 0
    failures: int = 0
    timeouts: int = 0
    # Seconds in the control steps, and of them in the condensed QP (its KKT solve, reduction
    # and solver call, physics.qp): the rest built the program's rows; per solve, the whole
    # step's seconds (solve_times).
    solve_time_s: float = 0.0
    qp_time_s: float = 0.0
    solve_times: Samples = field(default_factory=Samples)
    last_error: str = ""
    # Solves that had floor contacts to solve for (without, there is no program).
    contact_solves: int = 0
    # The balance margin: per solve, how far (m, floor plane) the walker's capture point is from
    # the reference's (capture_errors); and of the swing-foot solves (steps), how many
    # asked for a capture-point step at BalanceConfig.step_limit (steps_at_limit): an error that
    # one step cannot take up.
    capture_errors: Samples = field(default_factory=Samples)
    steps: int = 0
    steps_at_limit: int = 0
    # Per solve, the floor-plane length (m/s^2) of the centre of mass's feedback before
    # BalanceConfig.com_feedback_limit holds it (com_demands), and that limit: how often, and
    # how far, the walker asked for more than its feet were allowed to give. Both records are
    # bounded (physics.records): a viewer left running keeps its memory.
    com_limit: float = math.inf
    com_demands: Samples = field(init=False)

    def __post_init__(self):
        self.com_demands = Samples(above=self.com_limit)

    @property
    def max_solve_time_s(self) -> float:
        return self.solve_times.max if self.solve_times else 0.0

    @property
    def mean_solve_ms(self) -> float:
        return 1e3 * self.solve_time_s / max(self.solves, 1)

    def capture_error_cm(self) -> dict | None:
        """Median, 95th percentile and maximum of the capture-point errors, cm (None before a
        solve). Over 26 generated walks the median ranks with the walks' falls at Spearman 0.84
        and the 95th percentile at 0.93-0.94 (benchmarks/results/generated_balance.txt), where the
        falls are one noisy count per walk: a continuous measure of how near the walker came to
        falling."""
        if not self.capture_errors:
            return None
        e = 100.0 * self.capture_errors.values()
        return {"median": float(np.median(e)), "p95": float(np.percentile(e, 95)),
                "max": 100.0 * self.capture_errors.max}

    @property
    def steps_at_limit_fraction(self) -> float | None:
        """The share of swing-foot solves whose capture-point step reached the limit (None
        before any)."""
        return self.steps_at_limit / self.steps if self.steps else None

    @property
    def feedback_held_fraction(self) -> float | None:
        """The share of solves whose centre-of-mass feedback was held to the limit (None
        before any)."""
        return self.com_demands.exceed_fraction()

    def to_dict(self) -> dict:
        return {"solves": self.solves, "failures": self.failures, "timeouts": self.timeouts,
                "mean_solve_ms": self.mean_solve_ms, "max_solve_ms": 1e3 * self.max_solve_time_s,
                "mean_qp_ms": 1e3 * self.qp_time_s / max(self.solves, 1),
                "last_error": self.last_error, "capture_error_cm": self.capture_error_cm(),
                "steps_at_limit_fraction": self.steps_at_limit_fraction,
                "feedback_held_fraction": self.feedback_held_fraction,
                "com_demand_median": (float(np.median(self.com_demands.values()))
                                      if self.com_demands else None)}


# --------------------------------------------------------------------------------------------
# Pure pieces


def limit_blas_threads(n: int = 1) -> bool:
    """Ask the BLAS numpy uses for at most ``n`` threads (process-wide); whether it could.

    The controller's matrices are 60-130 wide: OpenBLAS threads cost more to wake than they
    save (a solve takes 5-10x longer with 2 threads on a busy 2-core machine), and a character
    is meant to run on one core. Uses threadpoolctl when installed, else OpenBLAS's own
    ``*_set_num_threads`` found among the loaded libraries (Linux).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        pass
    else:
        threadpool_limits(int(n), user_api="blas")
        return True
    import ctypes

    try:
        with open("/proc/self/maps") as fh:
            libs = {line.split()[-1] for line in fh if "blas" in line.lower() and ".so" in line}
    except OSError:
        return False
    for path in sorted(libs):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(int(n))
                return True
    return False


def pyramid_basis(normal: np.ndarray, mu: float, sides: int = 4) -> np.ndarray:
    """(3, sides) edges of the friction pyramid inscribed in the cone of ``mu`` about ``normal``.

    A force ``B @ lam`` with ``lam >= 0`` pushes along ``normal`` with a tangential part at most
    ``mu`` times the normal part (inscribed: the pyramid never promises more friction than the
    cone). Edges are unit vectors.
    """
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    # An inscribed polygon of the tangential disc has inradius mu*cos(pi/sides) at its edges'
    # midpoints; placing the vertices on the circle of radius mu keeps it inside the cone.
    ang = 2 * np.pi * np.arange(sides) / sides
    edges = n[:, None] + mu * (np.cos(ang)[None] * t1[:, None] + np.sin(ang)[None] * t2[:, None])
    return edges / np.linalg.norm(edges, axis=0, keepdims=True)


def pyramid_basis_batch(normals: np.ndarray, mu: float, sides: int = 4) -> np.ndarray:
    """(n, 3, sides) :func:`pyramid_basis` for each of ``normals`` (n, 3)."""
    n = np.round(np.asarray(normals, dtype=float).reshape(-1, 3), 9)
    out = np.empty((len(n), 3, sides))
    if len(n) and (n == n[0]).all():
        # One normal for all (a flat floor): one lookup.
        out[:] = _cached_basis(float(n[0, 0]), float(n[0, 1]), float(n[0, 2]), float(mu),
                               int(sides))
        return out
    for i, x in enumerate(n):
        out[i] = _cached_basis(float(x[0]), float(x[1]), float(x[2]), float(mu), int(sides))
    return out


@lru_cache(maxsize=256)
def _cached_basis(x: float, y: float, z: float, mu: float, sides: int) -> np.ndarray:
    # Floor contacts share a handful of normals (a flat floor: one).
    basis = pyramid_basis(np.array([x, y, z]), mu, sides)
    basis.flags.writeable = False
    return basis


class Rows:
    """Weighted least-squares rows ``sqrt(w) (A_a a + A_l lam - b)`` gathered block by block.

    Each block is scaled as it is added (callers reuse their Jacobian buffers) and the blocks
    are copied once into the stacked arrays; missing parts stay zero without being built.
    """

    def __init__(self, nv: int, k: int):
        self.nv, self.k = nv, k
        self._blocks: list = []
        self._r = 0
        self._d = np.zeros(nv)        # diagonal rows: weights and weighted targets
        self._dt = np.zeros(nv)

    def add_diagonal(self, weight, target: np.ndarray) -> None:
        """Rows ``sqrt(w_i) (a_i - target_i)``, one per dof, kept as vectors (see
        :mod:`physics.qp`): weight scalar or (nv,), target (nv,)."""
        w = np.broadcast_to(np.asarray(weight, dtype=float), (self.nv,))
        self._d += w
        self._dt += w * np.asarray(target, dtype=float)

    def diagonal(self):
        """(d (nv,), t (nv,)) of the diagonal rows (t 0 where d is), or None without any."""
        if not self._d.any():
            return None
        t = np.divide(self._dt, self._d, out=np.zeros(self.nv), where=self._d > 0)
        return self._d.copy(), t

    def add(self, weight, A_a: np.ndarray | None, b: np.ndarray,
            lam: np.ndarray | None = None) -> None:
        """weight: scalar or one per row; A_a (r, nv) or None (zeros); lam (r, k) or None."""
        if isinstance(weight, (float, int, np.number)):
            s = col = math.sqrt(weight)
        else:
            s = np.sqrt(np.asarray(weight, dtype=float))
            col = s[:, None]
        b = s * np.asarray(b, dtype=float)
        self._blocks.append((self._r, None if A_a is None else col * A_a,
                             None if lam is None else col * lam, b))
        self._r += len(b)

    def stacked(self):
        """(A_a (r, nv), A_l (r, k), b (r,)), every block's rows scaled by sqrt(weight)."""
        r = self._r
        A, L, B = np.zeros((r, self.nv)), np.zeros((r, self.k)), np.empty(r)
        for i, A_a, lam, b in self._blocks:
            j = i + len(b)
            if A_a is not None:
                A[i:j] = A_a
            if lam is not None:
                L[i:j] = lam
            B[i:j] = b
        return A, L, B


def cross_rows(r: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(n, 3, s) cross products r[i] x B[i, :, j] of r (n, 3) with the columns of B (n, 3, s)
    (np.cross over an inner axis moves the axes around first: two to three times the cost at
    these sizes)."""
    rx, ry, rz = r[:, 0, None], r[:, 1, None], r[:, 2, None]
    bx, by, bz = B[:, 0], B[:, 1], B[:, 2]
    return np.stack([ry * bz - rz * by, rz * bx - rx * bz, rx * by - ry * bx], axis=1)


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Angles (any shape, rad) moved by whole turns into [-pi, pi)."""
    return (np.asarray(x) + np.pi) % (2 * np.pi) - np.pi


def pd_acceleration(qerr: np.ndarray, verr: np.ndarray, a_ref: np.ndarray, kp, kd) -> np.ndarray:
    """Desired acceleration ``a_ref + kp qerr + kd verr`` (all (n,), gains scalar or (n,))."""
    return a_ref + kp * qerr + kd * verr


def step_offset(com_err, com_vel_err, stance_err, omega: float, t_land: float,
                gain: float = 1.0, drift: float = 0.0, limit: float = 0.3,
                lateral=None, lateral_gain: float | None = None) -> np.ndarray:
    """(3,) floor-plane offset of a swing foot's landing point from the reference's.

    Capture-point stepping on the linear inverted pendulum: the divergent component of motion
    ``xi = c + c'/omega`` runs away from the stance foot as ``exp(omega t)``. With the stance
    foot ``stance_err`` off the reference's, an error ``e`` in xi becomes
    ``e_T = stance_err + (e - stance_err) exp(omega t_land)`` by touchdown; landing ``e_T`` off
    the reference's landing point keeps the error from growing (``gain`` scales the
    exponential part), landing ``(1 + drift) e_T`` off makes it shrink step by step, so the
    walker comes back onto the reference's path. With ``lateral`` (a (3,) horizontal unit
    vector, the walker's sideways axis) and ``lateral_gain``, the exponential part's component
    along that axis is scaled by ``lateral_gain`` instead of ``gain``. All vectors (3,) in metres
    (m/s for ``com_vel_err``), vertical component ignored; the offset is clipped to ``limit``.
    """
    e = np.asarray(com_err, float) + np.asarray(com_vel_err, float) / omega
    s = np.asarray(stance_err, float)
    growth = math.exp(omega * max(t_land, 0.0))
    step = gain * (e - s) * growth
    if lateral is not None and lateral_gain is not None:
        along = float(np.dot((e - s) * growth, lateral))
        step += (lateral_gain - gain) * along * np.asarray(lateral, float)
    off = (1.0 + drift) * (s + step)
    off[2] = 0.0
    n = math.hypot(off[0], off[1])
    return off * (limit / n) if n > limit else off


def com_feedback(com_err, com_vel_err, kp: float, kd: float, limit: float = math.inf
                 ) -> np.ndarray:
    """(3,) centre-of-mass feedback acceleration ``kp e + kd e'`` (m/s^2), its floor-plane part
    scaled down to at most ``limit`` in length (the vertical part is never held: the floor
    pushes up as hard as it must). com_err, com_vel_err: (3,) reference minus walker, m and
    m/s, z up."""
    fb = kp * np.asarray(com_err, float) + kd * np.asarray(com_vel_err, float)
    return hold_floor_plane(fb, limit)


def hold_floor_plane(acc, limit: float) -> np.ndarray:
    """A copy of the (3,) acceleration ``acc`` with its floor-plane part (x, y) scaled down to
    at most ``limit`` in length; z as it is."""
    acc = np.array(acc, float)
    n = math.hypot(acc[0], acc[1])
    if n > limit:
        acc[:2] *= limit / n
    return acc


def lipm_omega(com_height: float, gravity: float = 9.81, min_height: float = 0.3) -> float:
    """The linear inverted pendulum's natural frequency ``sqrt(g / h)`` (1/s) for a centre of
    mass ``com_height`` m above the feet, the height held at least ``min_height`` (a crouching
    or falling walker would otherwise make the frequency blow up)."""
    return math.sqrt(gravity / max(com_height, min_height))


def capture_point_error(com, com_vel, ref_com, ref_com_vel, omega: float) -> np.ndarray:
    """(2,) floor-plane offset (m) of the walker's capture point from the reference's.

    The capture point (Pratt et al. 2006; the divergent component of motion of Englsberger et
    al. 2011) is ``xi = c + c' / omega`` on the linear inverted pendulum: where a foot must be
    for the centre of mass to come to rest over it. An error in it grows as ``exp(omega t)``
    unless the centre of pressure or a step takes it up, so it says how far the walker is from
    falling off the reference's motion, in metres of stepping. com, com_vel, ref_com,
    ref_com_vel: (3,) world, z up."""
    e = (np.asarray(com, float)[:2] - np.asarray(ref_com, float)[:2]
         + (np.asarray(com_vel, float)[:2] - np.asarray(ref_com_vel, float)[:2]) / omega)
    return e


# --------------------------------------------------------------------------------------------
# The controller


class BalanceController:
    """A QP tracking controller for a MuJoCo humanoid with a free root joint.

    model: an ``MjModel`` whose first joint is the character's free joint (dofs 0..5), every other
    dof driven by a joint torque (the caller applies :meth:`torque`'s output to dofs 6..nv-1 only:
    the root gets no force); floor contacts are contacts between a geom of the world body and a
    geom of the character.
    feet:  body ids of the feet (swing-foot tasks); their descendants (toes) count as the foot.
    """

    def __init__(self, model: mujoco.MjModel, feet: list[int], config: BalanceConfig | None = None,
                 repair: RepairConfig | None = None):
        self.config = config or BalanceConfig()
        self.repair = repair or RepairConfig()
        cfg = self.config
        if model.njnt < 1 or model.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError("the balance controller needs a model whose first joint is a free "
                             "joint (the character's root)")
        self.model = model
        if cfg.blas_threads is not None and not limit_blas_threads(cfg.blas_threads):
            log.info("could not limit BLAS threads; small solves may be slower")
        self.nv = model.nv
        self.na = model.nv - 6
        self.root_body = int(model.jnt_bodyid[0])
        self.mass = float(model.body_subtreemass[self.root_body])
        self.feet = [int(b) for b in feet]
        self._feet = np.array(self.feet, int)
        # Which foot each body belongs to (-1: none), so a toe contact counts as its foot's.
        self._foot_of = np.full(model.nbody, -1)
        for f, b in enumerate(self.feet):
            for c in range(model.nbody):
                k = c
                while k > 0 and k != b:
                    k = model.body_parentid[k]
                if k == b:
                    self._foot_of[c] = f
        self.stats = BalanceStats(com_limit=self.config.com_feedback_limit)
        self.qp = CondensedQP(cfg.solver, cfg.w_acc, cfg.w_force, cfg.solve_timeout_s)
        self._M = np.zeros((self.nv, self.nv))
        self._e = np.zeros(self.nv)
        # With hinges (and slides) only below the root, joint qpos are the dofs themselves
        # (qpos[7:] against qvel[6:]) and the per-substep hold needs no manifold arithmetic.
        self._flat_joints = bool(np.all(np.isin(model.jnt_type[1:], (mujoco.mjtJoint.mjJNT_HINGE,
                                                                     mujoco.mjtJoint.mjJNT_SLIDE))))
        # Hinges, whose angle errors are taken the short way round: a reference unwrapped over
        # a take (physics.frames.motion_to_qpos) reaches 2 pi and more where a generated walk's
        # joint turns over, and the simulated joint, held in its range, never follows it there.
        hinges = model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE
        self._hinge_dofs = model.jnt_dofadr[hinges]
        self._hinge_qpos = model.jnt_qposadr[hinges]
        self._jac = np.zeros((6, self.nv))
        self._jacdot = np.zeros((6, self.nv))
        kp = np.full(self.nv, cfg.joint_kp)
        kd = np.full(self.nv, cfg.joint_kd)
        kp[:3], kd[:3] = cfg.root_pos_kp, cfg.root_pos_kd
        kp[3:6], kd[3:6] = cfg.root_rot_kp, cfg.root_rot_kd
        w = np.full(self.nv, cfg.w_joint)
        w[:3], w[3:6] = cfg.w_root_pos, cfg.w_root_rot
        # Toes (bodies below a foot) are light: left to joint tracking at the common weight they
        # flap, and a swing toe pointing down catches the floor.
        toe_dofs = [i for i in range(6, self.nv)
                    if self._foot_of[model.dof_bodyid[i]] >= 0
                    and model.dof_bodyid[i] not in self.feet]
        w[toe_dofs] = cfg.w_toe
        self._kp, self._kd, self._sqrt_w = kp, kd, np.sqrt(w)
        self._leg_dofs = leg_dofs(model, self.feet)
        # Only a sideways gain of its own needs the root's sideways axis.
        self._lateral_local = (None if math.isnan(cfg.step_gain_lateral)
                               else self._rest_lateral_axis())
        self.reset()

    def _rest_lateral_axis(self) -> np.ndarray:
        """(3,) the root body's sideways axis in its own frame: from one foot to the other in
        the model's rest pose (its sign does not matter, the step gain acts along it)."""
        if len(self.feet) < 2:
            return np.array([0.0, 1.0, 0.0])
        d = mujoco.MjData(self.model)
        mujoco.mj_kinematics(self.model, d)
        v = d.xpos[self.feet[0]] - d.xpos[self.feet[1]]
        local = d.xmat[self.root_body].reshape(3, 3).T @ v
        return local / max(np.linalg.norm(local), 1e-9)

    def _lateral_axis(self, qpos: np.ndarray) -> np.ndarray | None:
        """(3,) horizontal unit sideways axis of the root at ``qpos``, None when it points up."""
        out = np.zeros(3)
        mujoco.mju_rotVecQuat(out, self._lateral_local, qpos[3:7])
        out[2] = 0.0
        n = math.hypot(out[0], out[1])
        return out / n if n > 1e-6 else None

    def reset(self) -> None:
        """Forget the plan and the warm start (a new take, a teleport)."""
        self._tau = np.zeros(self.na)
        self._plan_q = None
        self._plan_v = None
        self._plan_a = np.zeros(self.nv)
        self._plan_t = 0.0
        self._fallback = False
        self._stance_err = np.zeros(3)
        self.qp.reset()

    # ---- contacts

    def floor_contacts(self, data: mujoco.MjData):
        """The character's contacts with world geoms, deepest first, at most ``max_contacts``.

        Returns (pos (n, 3), normal (n, 3) pointing into the character, body (n,)).
        """
        n = data.ncon
        if n == 0:
            return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int)
        con = data.contact
        bodies = self.model.geom_bodyid[con.geom[:n]]            # (n, 2)
        keep = (bodies[:, 0] == 0) != (bodies[:, 1] == 0)
        first_is_world = bodies[:, 0] == 0
        # MuJoCo's normal points from geom1 to geom2: into the character when geom1 is the floor.
        normal = con.frame[:n, :3] * np.where(first_is_world, 1.0, -1.0)[:, None]
        body = np.where(first_is_world, bodies[:, 1], bodies[:, 0])
        idx = np.flatnonzero(keep)
        idx = idx[np.argsort(con.dist[:n][idx], kind="stable")][: self.config.max_contacts]
        return con.pos[:n][idx].copy(), normal[idx], body[idx].astype(int)

    def stance_feet(self, ref: ReferenceState, contact_feet: np.ndarray) -> np.ndarray:
        """(F,) bool: which feet stand, i.e. touch the floor while the reference plants them.

        A foot the reference still swings (a scuff, a landing the repair delays, a toe left on
        the floor at push-off) keeps its swing task instead, and its contacts carry nothing in
        the plan. Touching down shortly before the reference does counts as landing.
        """
        touching = np.zeros(len(self.feet), bool)
        touching[contact_feet[contact_feet >= 0]] = True
        if ref.foot_clearance is None:
            return touching
        planted = planted_feet(ref, self.repair)
        if ref.time_to_plant is not None:
            planted |= ((ref.time_to_plant < self.repair.early_landing_s)
                        & (np.asarray(ref.foot_clearance) < self.repair.early_landing_height))
        return touching & planted

    # ---- one solve

    def solve(self, data: mujoco.MjData, ref: ReferenceState, current: bool = False) -> bool:
        """Solve the QP at ``data``'s state; on success the plan holds until the next solve.

        current: the caller has just run ``mj_step1`` (or ``mj_forward``) on this state, so its
        kinematics, inertia, contacts and bias forces are up to date. Otherwise (after
        ``mj_step`` they describe the state before the step) they are recomputed first.
        Returns whether the solve succeeded; a failure (counted in ``stats``, logged) makes the
        plan a PD step toward ``ref`` until the next solve.
        """
        t0 = time.perf_counter()
        cfg = self.config
        m, nv = self.model, self.nv
        if not current:
            mujoco.mj_forward(m, data)
        mujoco.mj_subtreeVel(m, data)
        mujoco.mj_fullM(m, data, self._M)
        M = self._M
        h = data.qfrc_bias - data.qfrc_passive
        com = data.subtree_com[self.root_body].copy()
        com_vel = data.subtree_linvel[self.root_body].copy()
        ground = ref.foot_pos[:, 2].min() if ref.foot_pos is not None else 0.0
        omega = lipm_omega(ref.com[2] - ground, -m.opt.gravity[2])
        err = capture_point_error(com, com_vel, ref.com, ref.com_vel, omega)
        self.stats.capture_errors.append(math.hypot(err[0], err[1]))

        pos, normal, body = self.floor_contacts(data)
        nc = len(pos)
        k = nc * cfg.sides
        foot = self._foot_of[body]
        stance = self.stance_feet(ref, foot)
        self.last_stance = stance
        self.stats.contact_solves += nc > 0
        holds = (foot < 0) | stance[np.maximum(foot, 0)]      # contacts that support the body

        # Contact forces: per contact, the pyramid's edges B; G maps lam to generalised forces.
        B = pyramid_basis_batch(normal, cfg.friction, cfg.sides)           # (nc, 3, sides)
        Fsum = B.transpose(1, 0, 2).reshape(3, k)
        Mom = cross_rows(pos - com, B).transpose(1, 0, 2).reshape(3, k)
        rows = Rows(nv, k)
        Jc = np.empty((nc, 3, nv))                      # contact points' Jacobians
        for i in range(nc):
            mujoco.mj_jac(m, data, Jc[i], None, pos[i], body[i])
        G = (Jc.transpose(0, 2, 1) @ B).transpose(1, 0, 2).reshape(nv, k)
        held = np.flatnonzero(holds)
        if len(held):
            # Stance: every supporting point's acceleration cancels its slip velocity.
            Jd = np.empty((len(held), 3, nv))
            for j, i in enumerate(held):
                mujoco.mj_jacDot(m, data, Jd[j], None, pos[i], body[i])
            Jh = Jc[held]
            rows.add(cfg.w_contact, Jh.reshape(-1, nv),
                     (-cfg.slip_kd * (Jh @ data.qvel) - Jd @ data.qvel).reshape(-1))

        self._joint_rows(rows, data, ref, stance)
        if cfg.w_foot > 0 and ref.foot_pos is not None:
            self._foot_rows(rows, data, ref, stance, com, com_vel, omega)
        # Centre of mass: m a_com = sum f + m g (Newton, exact); horizontally weighted up by
        # com_horizontal (see BalanceConfig).
        fb = com_feedback(ref.com - com, ref.com_vel - com_vel, cfg.com_kp, cfg.com_kd)
        self.stats.com_demands.append(math.hypot(fb[0], fb[1]))
        a_com = ref.com_acc + hold_floor_plane(fb, cfg.com_feedback_limit)
        w_com = cfg.w_com * np.array([cfg.com_horizontal, cfg.com_horizontal, 1.0])
        rows.add(w_com, None, a_com - m.opt.gravity, lam=Fsum / self.mass)
        # Angular momentum about the centre of mass, damped towards zero.
        rows.add(cfg.w_angmom, None, -cfg.angmom_kd * data.subtree_angmom[self.root_body],
                 lam=Mom)
        # Joint torques (actuated rows of the equations of motion) kept small.
        rows.add(cfg.w_torque, M[6:], -h[6:], lam=-G[6:])

        # Contacts of a foot the reference swings carry nothing in the plan: the plan unloads
        # and lifts that foot rather than leaning on it.
        ub = np.repeat(np.where(holds | cfg.swing_contacts_support, cfg.force_max, 0.0),
                       cfg.sides)
        A_a, A_l, b = rows.stacked()
        res = self.qp.solve(A_a, A_l, b, M[:6], -G[:6], -h[:6], ub, rows.diagonal())
        self._record(res, time.perf_counter() - t0, data)
        Mdiag = np.diag(M)[6:]
        self._servo_kp, self._servo_kd = cfg.servo_kp * Mdiag, cfg.servo_kd * Mdiag
        self._fallback_kp, self._fallback_kd = cfg.fallback_kp * Mdiag, cfg.fallback_kd * Mdiag
        self._plan_q = data.qpos.copy()
        self._plan_v = data.qvel.copy()
        self._plan_t = data.time
        if res.ok:
            tau = M[6:] @ res.a + h[6:] - G[6:] @ res.lam
            self._tau = np.clip(tau, -cfg.torque_max, cfg.torque_max)
            self._plan_a = res.a
            self._fallback = False
            self.last_lam = res.lam
        else:
            self._fallback = True
            self._fallback_target = (self.nearest_turn(ref.qpos, data.qpos), ref.qvel.copy())
        return res.ok

    def nearest_turn(self, qpos: np.ndarray, near: np.ndarray) -> np.ndarray:
        """A copy of ``qpos`` (nq,) with each hinge angle moved by whole turns to the one
        nearest ``near``'s (the same pose)."""
        q, h = qpos.copy(), self._hinge_qpos
        q[h] = near[h] + wrap_angle(q[h] - near[h])
        return q

    def _record(self, res: QPResult, seconds: float, data: mujoco.MjData) -> None:
        st = self.stats
        st.solves += 1
        st.solve_time_s += seconds
        st.qp_time_s += res.seconds
        st.solve_times.append(seconds)
        if not res.ok:
            st.failures += 1
            if res.message.startswith("time-out"):
                st.timeouts += 1
            st.last_error = res.message
            log.warning("balance QP failed at t=%.3f s (%s); PD step instead (%d failures)",
                        data.time, res.message, st.failures)

    def _joint_rows(self, rows: "Rows", data, ref: ReferenceState, stance: np.ndarray) -> None:
        """Every dof's acceleration towards the PD-corrected reference. A leg's joints count
        ``stance_leg_scale`` / ``swing_leg_scale`` as much, so that its contacts and its foot
        task (where the foot lands, how high it clears the floor) decide."""
        cfg = self.config
        qerr = np.zeros(self.nv)
        mujoco.mj_differentiatePos(self.model, qerr, 1.0, data.qpos, ref.qpos)
        qerr[self._hinge_dofs] = wrap_angle(qerr[self._hinge_dofs])
        a_des = pd_acceleration(qerr, ref.qvel - data.qvel, ref.qacc, self._kp, self._kd)
        w = self._sqrt_w ** 2
        for f in range(len(self.feet)):
            w[self._leg_dofs[f]] *= cfg.stance_leg_scale if stance[f] else cfg.swing_leg_scale
        rows.add_diagonal(w, a_des)

    def _foot_rows(self, rows: "Rows", data, ref: ReferenceState, stance: np.ndarray,
                   com: np.ndarray, com_vel: np.ndarray, omega: float) -> None:
        """Swing feet towards the repaired reference pose, landing where balance needs them;
        standing feet towards the reference's orientation only (their contacts hold them, and
        rolling about the contacts lands the heel or lifts it)."""
        cfg, m = self.config, self.model
        v = data.qvel
        xpos = data.xpos[self._feet]                       # (F, 3)
        n_stance = int(np.count_nonzero(stance))
        if n_stance:
            self._stance_err = (xpos - ref.foot_pos)[stance].sum(axis=0) / n_stance
        lift = swing_lift(ref.sole_vel, ref.foot_clearance, self.repair)
        t_land = (ref.time_to_plant if ref.time_to_plant is not None
                  else np.full(len(self.feet), cfg.time_to_land_s))
        com_err, com_vel_err = com - ref.com, com_vel - ref.com_vel
        lateral = None if self._lateral_local is None else self._lateral_axis(ref.qpos)
        rerr = np.zeros(3)
        J, Jdot = self._jac, self._jacdot
        for f, b in enumerate(self.feet):
            mujoco.mj_jacBody(m, data, J[:3], J[3:], b)
            mujoco.mj_jacDot(m, data, Jdot[:3], Jdot[3:], xpos[f], b)
            vf = J @ v
            mujoco.mju_subQuat(rerr, ref.foot_quat[f], data.xquat[b])
            rerr_w = data.xmat[b].reshape(3, 3) @ rerr      # subQuat's is in the foot's frame
            ang = (ref.foot_angacc[f] + cfg.foot_rot_kp * rerr_w
                   + cfg.foot_kd * (ref.foot_angvel[f] - vf[3:]))
            if stance[f]:
                rows.add(cfg.w_foot_stance, J[3:], ang - Jdot[3:] @ v)
                continue
            shift = step_offset(com_err, com_vel_err, self._stance_err, omega,
                                t_land[f], cfg.step_gain, cfg.step_drift, cfg.step_limit,
                                lateral, cfg.step_gain_lateral)
            self.stats.steps += 1
            # step_offset scales a longer step onto the limit exactly.
            if cfg.step_limit > 0 and math.hypot(shift[0], shift[1]) >= cfg.step_limit * (1 - 1e-9):
                self.stats.steps_at_limit += 1
            perr = ref.foot_pos[f] + shift - xpos[f]
            perr[2] += lift[f]
            acc = np.empty(6)
            acc[:3] = (ref.foot_acc[f] + cfg.foot_kp * perr
                       + cfg.foot_kd * (ref.foot_vel[f] - vf[:3]))
            acc[3:] = ang
            rows.add(cfg.w_foot, J, acc - Jdot @ v)

    # ---- every physics step

    def torque(self, data: mujoco.MjData) -> np.ndarray:
        """(nv - 6,) joint torques for ``data``'s current state under the current plan."""
        m = self.model
        if self._plan_q is None:
            return np.zeros(self.na)
        e = self._e
        if self._fallback:
            qref, vref = self._fallback_target
            if self._flat_joints:
                err = qref[7:] - data.qpos[7:]
            else:
                mujoco.mj_differentiatePos(m, e, 1.0, data.qpos, qref)
                err = e[6:]
            return self._fallback_kp * err + self._fallback_kd * (vref[6:] - data.qvel[6:])
        # Hold the plan: PD towards the state the QP's accelerations predict by now.
        s = data.time - self._plan_t
        v_pred = self._plan_v[6:] + s * self._plan_a[6:]
        if self._flat_joints:
            err = self._plan_q[7:] + s * (self._plan_v[6:] + (0.5 * s) * self._plan_a[6:]) \
                - data.qpos[7:]
        else:
            q_pred = self._plan_q.copy()
            mujoco.mj_integratePos(m, q_pred, self._plan_v + (0.5 * s) * self._plan_a, s)
            mujoco.mj_differentiatePos(m, e, 1.0, data.qpos, q_pred)
            err = e[6:]
        return self._tau + self._servo_kp * err + self._servo_kd * (v_pred - data.qvel[6:])




# --------------------------------------------------------------------------------------------
# The Tracker's "balance" mode


class BalanceTracking:
    """:class:`BalanceController` as a :class:`physics.tracking.Tracker` controller.

    The tracker's position servos are turned off (gain 0): every joint torque comes from the QP,
    applied through ``qfrc_applied`` on the hinges only. A finite reference (a Motion) is known
    in full and sampled exactly (:class:`MotionReference`); a live stream through
    :class:`StreamReference`. The QP runs every ``round(physics rate / control_hz)`` substeps.

    Options: set ``tracker_config.balance`` (a :class:`BalanceConfig`) and/or
    ``tracker_config.repair`` (a :class:`RepairConfig`) on the TrackerConfig before building
    the Tracker.
    """

    name = "balance"

    def __init__(self, tracker):
        self.tracker = tracker
        cfg = tracker.config.balance or BalanceConfig()
        self.repair = tracker.config.repair or RepairConfig()
        model = tracker.model
        tracker.set_servo_gains(0.0)
        self.feet = foot_bodies(model, tracker.layout.sole_geoms)
        self.controller = BalanceController(model, self.feet, cfg, self.repair)
        self.stats = self.controller.stats
        self.every = max(1, int(round(1.0 / (cfg.control_hz * model.opt.timestep))))
        self._reference = None
        self._stream = None
        self._sub = 0
        self._frame_t = 0.0
        self._follow_rate = cfg.follow_rate if cfg.follow_stance else 0.0
        self._lookahead = cfg.stream_lookahead
        # (3,) metres the reference is moved by following the stance (x, y; z stays 0).
        self.follow = np.zeros(3)

    @property
    def applied_repair(self) -> RepairConfig | None:
        """The reference repair actually in use (a live stream turns the foot lock and the
        centre-of-mass re-planning off, and plants its frames one by one: physics/planting.py),
        None before the first frame."""
        if self._stream is not None:
            return self._stream.repair
        return self.repair if self._reference is not None else None

    def support_check(self):
        """What the repaired whole-take reference asks of its feet
        (:meth:`physics.reference.MotionReference.support_check`); None for a live stream, whose
        reference is rebuilt frame by frame, and before the first frame."""
        return self._reference.support_check() if self._reference is not None else None

    def _motion_reference(self):
        """The whole reference Motion, placed and anchored as the tracker does it (None for a
        stream)."""
        from physics.frames import motion_to_qpos
        from physics.tracking import MotionReference as WholeMotion

        # The tracker's own wrapper of a Motion, not any stream that has a ``motion``.
        if not isinstance(self.tracker.reference, WholeMotion):
            return None
        rotations, translations = self.tracker.tracked_pose    # the pose smoothing applied
        qpos = motion_to_qpos(self.tracker.layout, rotations, translations,
                              self.tracker.height_offset)
        qpos[:, :3] += self.tracker.anchor_offsets     # the tracker's stance anchoring
        return MotionReference(self.tracker.model, qpos, self.tracker.config.fps, self.feet,
                               self.repair)

    def reset(self) -> None:
        self.controller.reset()
        self._sub = 0

    def start_state(self, time_s: float, qpos: np.ndarray, qvel: np.ndarray):
        """(qpos, qvel) to start or reset the simulation in at ``time_s``: the repaired
        reference's state (its velocity only if the tracker's is a motion's, not zero after a
        jump), for a live stream its newest frame's; before a stream's first frame the
        tracker's own. ``qpos`` is the tracker's reference pose, already moved by
        :attr:`follow` (a reset) or before any following (the start)."""
        if self._reference is None and self._stream is None:
            t0 = time.perf_counter()
            self._build_reference()
            self.tracker.add_repair_time(time.perf_counter() - t0)
        if self._reference is None and self._stream._ref is None:
            return qpos.copy(), qvel
        # A stream's newest frame, like a whole take's, is lifted where its planted feet dip
        # below the floor: reset onto the pose as given, such a foot would start inside it.
        state = self.reference_at(time_s)
        # The reference's hinge angles are unwrapped over the take (a joint that spins in a
        # generated walk reaches 4 pi); started there, a joint far outside its range explodes.
        q = self.controller.nearest_turn(state.qpos, qpos)
        # A reference that jumps (a generator's re-seed) has no velocity to start with.
        moving = np.any(qvel) and self.tracker._continuous(state.qvel)
        return q, state.qvel.copy() if moving else np.zeros_like(qvel)

    def _build_reference(self) -> None:
        """The whole Motion repaired, or for a live stream a StreamReference."""
        self._reference = self._motion_reference()
        if self._reference is None:
            tr = self.tracker
            self._stream = StreamReference(tr.model, tr.config.fps, self.feet, self.repair,
                                           default_landing_s=self.controller.config.time_to_land_s)

    def frame(self, q_from: np.ndarray, q_to: np.ndarray, v_ref: np.ndarray) -> None:
        tr = self.tracker
        self._frame_t = tr.frame / tr.config.fps
        if self._reference is None and self._stream is None:   # a mode set after the start
            self._build_reference()
        if self._stream is not None:
            ahead = tr.peek(self._lookahead) if self._lookahead else ()
            self._stream.push(self._frame_t, q_from, q_to, ahead)
        self._i = 0
        self._follow_stance()

    def _follow_stance(self) -> None:
        """Move :attr:`follow` towards the floor-plane gap between the simulated standing feet
        and the reference's (see BalanceConfig.follow_stance)."""
        stance = getattr(self.controller, "last_stance", None)
        if not self._follow_rate or stance is None or not stance.any():
            return
        src = self._stream if self._stream is not None else self._reference
        ref = src.at(self._frame_t)
        feet = self.tracker.data.xpos[self.feet][stance, :2]
        gap = (feet - ref.foot_pos[stance, :2]).mean(axis=0)
        self.follow[:2] += self._follow_rate * (gap - self.follow[:2])

    def reference_at(self, time_s: float) -> ReferenceState:
        """The (repaired) reference state at ``time_s``, moved by :attr:`follow`."""
        src = self._stream if self._stream is not None else self._reference
        state = src.at(time_s)
        if self.follow.any():
            shift = self.follow[:2]
            state.qpos[:2] += shift
            state.com[:2] += shift
            if state.foot_pos is not None:
                state.foot_pos[:, :2] += shift
        return state

    def __call__(self, model, data, q_target, v_target) -> None:
        t = self._frame_t + self._i * model.opt.timestep
        if self._sub % self.every == 0:
            self.controller.solve(data, self.reference_at(t), current=True)  # after mj_step1
        data.qfrc_applied[6:] = self.controller.torque(data)
        self._sub += 1
        self._i += 1
