"""The balance controller's quadratic program, condensed onto the contact forces.

The program is a weighted least-squares problem over accelerations ``a`` (n) and friction-cone
coefficients ``lam`` (k), with a few equality rows (the floating base's equations of motion) and
bounds on ``lam`` only::

    minimise   |A_a a + A_l lam - b|^2 + sum_i d_i (a_i - t_i)^2 + eps_a |a|^2 + eps_l |lam|^2
    subject to E_a a + E_l lam = e,        0 <= lam <= ub

The optional diagonal rows (weights d, targets t; "diag") are rows of A_a that hold a single
one, given as vectors: the balance controller's per-dof tracking rows, a third of all rows,
enter the normal equations without a matrix product.

For a fixed ``lam`` the optimal ``a`` is affine in ``lam`` (one KKT solve with k + 1 right-hand
sides), so substituting it leaves a k-variable QP with bounds only: exact, and far smaller than
the full program. That small QP goes to a casadi ``conic`` solver built once per contact count
(a fixed sparsity each) and warm-started from the previous solution of the same size.

Speed matters here (the balance mode solves this 100 times per simulated second). The reduced
Hessian and gradient come from the KKT solution's multipliers instead of the reduced rows (see
:func:`reduced_objective`), and the solver is called through casadi's zero-copy buffers
(``Function.buffer``) on preallocated arrays: the keyword call converts every argument to a
``DM`` first, which took 140 of its 150 microseconds for 20 variables.
"""
from __future__ import annotations

import io
import math
import time
from contextlib import nullcontext, redirect_stdout
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.linalg import lapack

SOLVERS = ("daqp", "qpoases", "osqp", "proxqp", "qrqp")


@dataclass
class QPResult:
    """a (n,), lam (k,); ok False with a message when the solver failed or timed out."""

    a: np.ndarray
    lam: np.ndarray
    ok: bool
    message: str
    seconds: float


def _kkt(A_a, A_l, b, E_a, E_l, e, eps_a: float, diag=None):
    """Solve the KKT system of the program in ``a`` for fixed ``lam``, with k + 1 right-hand
    sides. Returns (X = A_a' A_l (n, k), P (n, k), p (n,), Y (m, k), y (m,)): a = P lam + p and
    the equality rows' multipliers Y lam + y. ``diag``: None or (d (n,), t (n,))."""
    n = A_a.shape[1]
    k = A_l.shape[1]
    m = E_a.shape[0]
    At = A_a.T
    X = At @ A_l
    K = np.zeros((n + m, n + m))
    K[:n, :n] = At @ A_a
    K.flat[:(n + m) * n:n + m + 1] += eps_a      # the diagonal of the (n, n) block
    K[:n, n:] = E_a.T
    K[n:, :n] = E_a
    rhs = np.empty((n + m, k + 1))
    rhs[:n, :k] = -X
    rhs[:n, k] = At @ b
    if diag is not None:
        d, t = diag
        K.flat[:(n + m) * n:n + m + 1] += d
        rhs[:n, k] += d * t
    rhs[n:, :k] = -E_l
    rhs[n:, k] = e
    # LAPACK's LU directly, in place: numpy.linalg.solve's wrapping costs a quarter of the call
    # at this size.
    _, _, sol, info = lapack.dgesv(K, rhs, overwrite_a=1, overwrite_b=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular KKT matrix (LAPACK dgesv info {info})")
    return X, sol[:n, :k], sol[:n, k], sol[n:, :k], sol[n:, k]


def condense(A_a, A_l, b, E_a, E_l, e, eps_a: float, diag=None):
    """The reduced least-squares problem in ``lam`` after eliminating ``a``.

    A_a (r, n), A_l (r, k), b (r,): objective rows; E_a (m, n), E_l (m, k), e (m,): equality rows.
    Returns (P (n, k), p (n,), R (r + n, k), c (r + n,)) with a = P lam + p on the constraint
    manifold and the objective |R lam - c|^2 (the ``eps_a |a|^2`` regulariser included as its
    last n rows; with ``diag`` (d, t), n more rows for the diagonal rows, and the objective up
    to a constant). Raises numpy.linalg.LinAlgError when the equality rows are degenerate.
    """
    _, P, p, _, _ = _kkt(A_a, A_l, b, E_a, E_l, e, eps_a, diag)
    s = np.sqrt(eps_a)
    R = [A_a @ P + A_l, s * P]
    c = [b - A_a @ p, -s * p]
    if diag is not None:
        sd = np.sqrt(diag[0])
        R.append(sd[:, None] * P)
        c.append(sd * (diag[1] - p))
    return P, p, np.vstack(R), np.concatenate(c)


def reduced_objective(A_a, A_l, b, E_a, E_l, e, eps_a: float, diag=None):
    """(P, p, H (k, k), g (k,)): :func:`condense`'s a = P lam + p and its objective as
    lam' H lam + 2 g' lam + const, that is H = R'R and g = -R'c, without forming R.

    With H_aa = A_a'A_a + eps_a I and X = A_a'A_l, the KKT rows give H_aa P = -X - E_a'Y and
    E_a P = -E_l, so P'H_aa P = -P'X + E_l'Y and R'R = P'H_aa P + P'X + X'P + A_l'A_l
    = X'P + E_l'Y + A_l'A_l; likewise -R'c = X'p + E_l'y - A_l'b. That replaces two products
    with the r + n reduced rows by one (n, k) product. The diagonal rows enter through H_aa and
    the KKT right-hand side only, so the same two formulas hold with them.
    """
    X, P, p, Y, y = _kkt(A_a, A_l, b, E_a, E_l, e, eps_a, diag)
    H = X.T @ P + E_l.T @ Y + A_l.T @ A_l
    H += H.T
    H *= 0.5            # symmetric to rounding, as R'R is
    g = X.T @ p + E_l.T @ y - A_l.T @ b
    return P, p, H, g


class _Buffers:
    """Preallocated arguments and results of one conic solver, bound to it without copies.
    (casadi reads the memory column-major: ``h`` is symmetric, so numpy's order is the same.)"""

    def __init__(self, fn: ca.Function, k: int):
        self.h = np.zeros((k, k))
        self.g = np.zeros(k)
        self.lbx = np.zeros(k)
        self.ubx = np.zeros(k)
        self.x0 = np.zeros(k)
        self.lam_x0 = np.zeros(k)
        self.x = np.zeros(k)
        self.lam_x = np.zeros(k)
        self.fn = fn            # the buffer evaluates this Function: keep it alive
        self.buf, self.trigger = fn.buffer()
        for i, name in enumerate(fn.name_in()):
            if name in ("h", "g", "lbx", "ubx", "x0", "lam_x0"):
                self.buf.set_arg(i, memoryview(getattr(self, name)))
        for i, name in enumerate(fn.name_out()):
            if name in ("x", "lam_x"):
                self.buf.set_res(i, memoryview(getattr(self, name)))


class CondensedQP:
    """Solves the program above; one casadi solver per size ``k``, built on first use."""

    def __init__(self, solver: str = "daqp", eps_a: float = 1e-4, eps_l: float = 1e-6,
                 timeout_s: float = 0.05):
        if solver not in SOLVERS:
            raise ValueError(f"unknown QP solver {solver!r}; choose one of {SOLVERS}")
        if not ca.has_conic(solver):
            raise ValueError(f"casadi has no {solver!r} plugin on this machine")
        for name, v, inf_ok in (("eps_a", eps_a, False), ("eps_l", eps_l, False),
                                ("timeout_s", timeout_s, True)):    # no time limit: inf
            if not (isinstance(v, (int, float)) and v >= 0 and (inf_ok or math.isfinite(v))):
                raise ValueError(f"CondensedQP {name} must be a number >= 0"
                                 f"{'' if inf_ok else ' and finite'}, got {v!r}")
        self.solver = solver
        self.eps_a = float(eps_a)
        self.eps_l = float(eps_l)
        self.timeout_s = float(timeout_s)
        self._solvers: dict[int, _Buffers] = {}
        self._warm: set[int] = set()   # sizes whose buffers hold a usable warm start

    def _conic(self, k: int) -> _Buffers:
        if k not in self._solvers:
            # A failed solve raises (caught in solve), so a success needs no stats query.
            opts: dict = {"error_on_fail": True}
            if self.solver == "qpoases":
                opts["printLevel"] = "none"
            elif self.solver == "osqp":
                opts["osqp"] = {"verbose": False}
            elif self.solver == "qrqp":
                opts["print_iter"] = False
                opts["print_header"] = False
            # qpOASES prints its licence banner for every problem object it makes (the
            # Function's and the buffer's), printLevel notwithstanding; casadi sends it through
            # sys.stdout, so it is caught there instead of landing in the user's output.
            quiet = redirect_stdout(io.StringIO()) if self.solver == "qpoases" else nullcontext()
            with quiet:
                fn = ca.conic(f"balance_qp_{k}", self.solver,
                              {"h": ca.Sparsity.dense(k, k), "a": ca.Sparsity(0, k)}, opts)
                self._solvers[k] = _Buffers(fn, k)
        return self._solvers[k]

    def reset(self) -> None:
        self._warm.clear()

    def solve(self, A_a, A_l, b, E_a, E_l, e, ub, diag=None) -> QPResult:
        """Solve; ``ub`` (k,) upper bounds of ``lam`` (lower bounds are 0); ``diag`` None or
        (d (n,) >= 0, t (n,)), the diagonal rows."""
        t0 = time.perf_counter()
        k = A_l.shape[1]
        try:
            P, p, H, g = reduced_objective(A_a, A_l, b, E_a, E_l, e, self.eps_a, diag)
        except np.linalg.LinAlgError as err:
            return QPResult(np.zeros(A_a.shape[1]), np.zeros(k), False,
                            f"degenerate equations of motion ({err})", time.perf_counter() - t0)
        if k == 0:
            return QPResult(p, np.zeros(0), True, "", time.perf_counter() - t0)
        qp = self._conic(k)
        qp.h[:] = H
        qp.h.flat[::k + 1] += self.eps_l
        qp.g[:] = g
        qp.ubx[:] = ub
        if k in self._warm:
            qp.x0[:] = qp.x
            qp.lam_x0[:] = qp.lam_x
        else:
            qp.x0[:] = 0.0
            qp.lam_x0[:] = 0.0
        self._warm.discard(k)
        qp.x[:] = np.nan     # a solver that writes nothing must not look like a solution
        try:
            qp.trigger()
        except RuntimeError as err:  # the solver failed, or casadi refused the problem
            status = str(err).strip()
            if "process failed" in status:  # the solver ran and failed: say how
                status = f"return status {qp.buf.stats().get('return_status', '?')}"
            return QPResult(p, qp.x.copy(), False, f"{self.solver}: {status}",
                            time.perf_counter() - t0)
        lam = qp.x.copy()
        seconds = time.perf_counter() - t0
        if not np.all(np.isfinite(lam)):
            return QPResult(p, lam, False, f"{self.solver}: non-finite solution", seconds)
        self._warm.add(k)     # a late solution is still a good start for the next solve
        if seconds > self.timeout_s:
            return QPResult(p, lam, False, f"time-out: {seconds * 1e3:.1f} ms > "
                            f"{self.timeout_s * 1e3:.0f} ms", seconds)
        return QPResult(P @ lam + p, lam, True, "", seconds)
