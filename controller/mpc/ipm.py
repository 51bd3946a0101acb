"""Primal barrier interior-point method with dynamic constraints (thesis Algorithm 2, Sec. 3.2).

Every iterate is strictly feasible (it starts from the passive emulation of Eq. 3.16 and each
step stops at a fraction eta of the way to the boundary), so the solver is *anytime*: with a
time budget it returns the current iterate when the budget runs out, and that iterate is a
passive (realisable) input sequence.

Readings of the garbled equations:

* Eq. 3.11  V_mu = U^T H U + 2 g^T U - mu * sum(log(A U - b)).
* Eq. 3.12-3.13  grad = 2 H U + 2 g - mu A^T (1/s), Hess = 2 H + mu A^T diag(1/s^2) A, s = A U - b.
* Eq. 3.14  Hess dU = -grad, solved by Cholesky.
* Eq. 3.19-3.20  alpha*_(k,l) = min over the rows m of passivity group (k,l) with (A dU)_m < 0 of
  -s_m / (A dU)_m; the switch candidate pc is the group with the smallest alpha*; alpha*_bar is
  the same bound over every other row.
* Eq. 3.21  with the candidate flipped (Eq. 3.18: A <- -A, db <- -db on its rows), the rows now
  violated (I^nu) give alpha >= beta_m, the rows satisfied (I^sigma) with a negative slope give
  alpha <= beta_m, beta_m = -s'_m/(A' dU)_m: [alpha-_sw, alpha+_sw]. Then
  D1 = [alpha-_sw, min(eta alpha+_sw, eta alpha*_bar, 1)] (switch), D2 = [0, min(eta alpha*, 1)]
  (no switch), alpha = max(D1 u D2); switch when the maximum lies in D1 only.

Implementation. On this 28-variable problem the time goes into numpy call overhead, so the
solver works in place on arrays preallocated once per problem size (:class:`_Work`): the signed
constraint matrix A is kept from cycle to cycle and only the groups whose side differs are
negated; the Newton system is solved for x = -dU (right-hand side +grad, so n = A x = -A dU
gives the step bounds s/n over the rows with n > 0 without a negation) by LAPACK dposv in place;
the switch test handles the r rows of the candidate as Python floats. Every floating-point
operation is the one of the straightforward version (controller/mpc/reference.py), in the same
order and through the same BLAS calls on the same memory layouts, so the iterates are bit for
bit the same (tests/controller/test_ipm_reference.py) -- which matters because after a switch
the Newton matrix can reach a condition number ~1e9, where a merely reordered sum already moves
U by ~1e-8.

Fast-path checks: a step alpha <= eta * min(s/n) (eta <= 0.999) keeps every slack positive in
floating point, so the incremental slack test of the reference (s + alpha A dU > 0) can only fail
on non-finite data; the exact slacks A U - b are tested every iteration, and when that test fails
the step is redone exactly as in the reference (:meth:`InteriorPointSolver._checked_step`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from controller.mpc.formulation import QpData

_dposv = lapack.dposv  # Cholesky factor-and-solve of a symmetric positive definite system
_min = np.minimum.reduce  # ndarray.min() without its Python-level wrapper (the same value)
_INF = math.inf
_ETA_FAST = 0.999  # largest eta for which the fast-path slack argument holds with margin


@dataclass
class SolveResult:
    """Solver outcome: U (n_u,) the normalised input sequence (u / u_max, u_0 first)."""

    U: np.ndarray
    iterations: int
    status: str  # "ok", "budget" (stopped by the time budget), "failed"
    elapsed: float  # s
    switches: int = 0
    objective: float = float("nan")
    p: np.ndarray | None = None

    @property
    def success(self) -> bool:
        """Status 'ok' or 'budget' and a finite U."""
        return self.status in ("ok", "budget") and bool(np.isfinite(self.U).all())


class _Work:
    """Work arrays for QPs sharing A_plus (n_pass rows) and H, with up to m_max rows in all
    (passivity, the 8 box rows of u_0, rattle space); a cycle with m rows uses the views [:m].

    ``A`` holds the signed rows p_g A_plus (QpData.all_rows) for the side pattern ``p_A``, so a
    new cycle only negates the groups whose side differs."""

    def __init__(self, qp: QpData, m_max: int) -> None:
        n, n_pass = qp.n_u, qp.A_plus.shape[0]
        self.A_plus, self.H = qp.A_plus, qp.H  # the fixed data this was built for
        self.n_pass, self.m_max, self.r = n_pass, m_max, qp.rows_per_group
        self.H2 = 2.0 * qp.H
        self.A = np.zeros((m_max, n))
        self.A[:n_pass] = qp.A_plus
        self.p_A = np.ones(n_pass // self.r)
        E = np.eye(n)[:4]
        self.A[n_pass:n_pass + 4] = E
        self.A[n_pass + 4:n_pass + 8] = -E
        self.Aw = np.empty((m_max, n))
        self.b = np.empty(m_max)
        self.inv = np.empty(m_max)
        self.nd = np.empty(m_max)
        self.ratio = np.empty(m_max)
        self.pos = np.empty(m_max, dtype=bool)
        self.hess = np.empty((n, n))
        self.rhs = np.empty(n)
        self.tmp = np.empty(n)

    def fits(self, qp: QpData, m: int) -> bool:
        """Whether these arrays serve ``qp`` (same A_plus, H and r) with ``m`` rows in all."""
        return (qp.A_plus is self.A_plus and qp.H is self.H and m <= self.m_max
                and qp.rows_per_group == self.r)

    def flip(self, g: int) -> None:
        """Negate the rows of passivity group ``g`` and its side in p_A (Eq. 3.18)."""
        rows = slice(g * self.r, g * self.r + self.r)
        self.A[rows] *= -1.0
        self.p_A[g] = -self.p_A[g]


class InteriorPointSolver:
    """Algorithm 2 with fixed mu (mu_decrease < 1 only for tests against an exact QP solver).

    An instance keeps its work arrays between calls: one instance per controller, not shared
    between threads (the returned U and p are fresh arrays)."""

    name = "ipm"

    def __init__(self, mu: float = 0.1, eta: float = 0.95, n_max: int = 8,
                 switching: bool = True, mu_decrease: float = 1.0, tol: float = 0.0) -> None:
        self.mu, self.eta, self.n_max = mu, eta, n_max
        self.switching, self.mu_decrease, self.tol = switching, mu_decrease, tol
        self._work: _Work | None = None

    def _workspace(self, qp: QpData, m: int) -> _Work:
        ws = self._work
        if ws is None or not ws.fits(qp, m):
            ws = self._work = _Work(qp, max(m, qp.A_plus.shape[0] + 8 + 16))
        return ws

    def _rows(self, qp: QpData, ws: _Work, p: np.ndarray, m: int) -> tuple[np.ndarray,
                                                                             np.ndarray]:
        """(A, b) of every row, A U >= b, as QpData.all_rows(p), in the work arrays."""
        n_pass, r = ws.n_pass, ws.r
        for g in np.flatnonzero(ws.p_A != p).tolist():
            ws.flip(g)
        A, b = ws.A[:m], ws.b[:m]
        n_rs = m - n_pass - 8
        if n_rs:
            A[n_pass + 8:] = qp.A_rs
            b[n_pass + 8:] = qp.b_rs
        np.multiply(np.repeat(p, r), qp.b_var, out=b[:n_pass])
        b[:n_pass] += qp.b_const
        b[n_pass:n_pass + 4] = qp.box_lo
        np.negative(qp.box_hi, out=b[n_pass + 4:n_pass + 8])
        return A, b

    def solve(self, qp: QpData, time_budget_s: float | None = None) -> SolveResult:
        """Algorithm 2 on one cycle's QP (MpcFormulation.qp) from its strictly feasible U0.

        Args:
            time_budget_s: wall time, s; when it runs out the current (feasible) iterate is
                returned with status 'budget' (None: no limit).

        Returns:
            U (n_u,), iterations, status, side switches, objective and the final p (n_groups,).
        """
        t0 = time.perf_counter()
        deadline = None if time_budget_s is None else t0 + time_budget_s
        eta, mu = self.eta, self.mu
        fast = eta <= _ETA_FAST
        r = qp.rows_per_group
        n_pass = qp.A_plus.shape[0]
        n_groups = n_pass // r
        m = n_pass + 8 + qp.A_rs.shape[0]
        ws = self._workspace(qp, m)
        p = qp.p.copy()
        A, b = self._rows(qp, ws, p, m)
        H2, g2 = ws.H2, 2.0 * qp.g
        Aw, inv, nd, ratio, pos = ws.Aw[:m], ws.inv[:m], ws.nd[:m], ws.ratio[:m], ws.pos[:m]
        AT, AwT = A.T, Aw.T
        hess, rhs, tmp = ws.hess, ws.rhs, ws.tmp
        U = qp.U0.copy()
        s = A @ U - b
        if not _min(s) > 0:
            return SolveResult(U, 0, "failed", time.perf_counter() - t0, p=p)
        status, it, switches = "ok", 0, 0
        switching = self.switching and n_groups > 0
        n_max, perf = self.n_max, time.perf_counter
        while it < n_max:
            if deadline is not None and perf() >= deadline:
                status = "budget"
                break
            # Eq. 3.12-3.13: rhs = grad = 2HU + 2g - mu A^T (1/s); hess = 2H + mu Aw^T Aw
            np.divide(1.0, s, out=inv)
            np.multiply(AT, inv, out=AwT)  # Aw = diag(1/s) A (the same products, row by row)
            np.dot(H2, U, out=rhs)
            rhs += g2
            np.dot(AT, inv, out=tmp)
            tmp *= mu
            rhs -= tmp
            np.dot(AwT, Aw, out=hess)
            hess *= mu
            hess += H2
            # Eq. 3.14: hess x = grad, x = -dU (Cholesky in place; hess is symmetric, so its
            # transpose is the Fortran-ordered matrix dposv wants)
            _, x, info = _dposv(hess.T, rhs, overwrite_a=1, overwrite_b=1)
            if info != 0:
                status = "failed"
                break
            np.dot(A, x, out=nd)  # nd = -A dU
            np.greater(nd, 0.0, out=pos)
            ratio.fill(_INF)
            np.divide(s, nd, out=ratio, where=pos)  # -s/(A dU) where A dU < 0
            i_min = int(ratio.argmin())
            alpha = min(eta * float(ratio[i_min]), 1.0)
            switch = None
            if switching and alpha < 1.0 and i_min < n_pass:
                switch = self._switch_step(qp, s, nd, ratio, i_min, r, alpha)
            step = None
            if fast:  # the step without the incremental slack tests (module docstring)
                pc = None
                if switch is not None:
                    alpha_sw, pc, sf, df = switch
                    ok = True
                    for sj, dj in zip(sf, df, strict=True):
                        if not sj + alpha_sw * dj > 0:
                            ok = False
                            break
                    if ok:
                        alpha_f = alpha_sw
                        _switch(qp, ws, b, p, pc)
                else:
                    ok, alpha_f = True, alpha
                if ok:
                    U_new = U - alpha_f * x
                    s_new = A @ U_new - b  # exact slacks (no drift from incremental updates)
                    if _min(s_new) > 0:
                        step = U_new, s_new, alpha_f, int(pc is not None)
                    elif pc is not None:
                        _switch(qp, ws, b, p, pc)  # undo
            if step is None:  # the reference's step logic with all its checks
                step = self._checked_step(qp, ws, A, b, U, x, s, nd, alpha, switch, p)
                if step is None:
                    status = "failed"
                    break
            U_new, s_new, alpha, switched = step
            if s_new is None:
                break  # keep the last strictly feasible iterate
            switches += switched
            U, s = U_new, s_new
            it += 1
            mu *= self.mu_decrease
            if self.tol > 0 and alpha * float(np.max(np.abs(x))) < self.tol:
                break
        return SolveResult(U, it, status, time.perf_counter() - t0, switches=switches,
                           objective=qp.objective(U), p=p)

    def _checked_step(self, qp, ws, A, b, U, x, s, nd, alpha, switch, p):
        """The step of the reference implementation with every safety check: (U, s, alpha,
        switched) for a step, (U, None, alpha, 0) to stop at the current iterate, None on
        failure."""
        d = -nd
        if switch is not None:
            alpha_sw, pc, sf, df = switch
            rows = slice(pc * ws.r, pc * ws.r + ws.r)
            s_new = s + alpha_sw * d
            s_new[rows] = np.asarray(sf) + alpha_sw * np.asarray(df)
            if s_new.min() > 0:
                _switch(qp, ws, b, p, pc)
                alpha = alpha_sw
            else:
                switch = None
        if switch is None:
            s_new = s + alpha * d
            tries = 0
            while not s_new.min() > 0 and tries < 30:  # numerical safety: stay interior
                alpha *= 0.5
                s_new = s + alpha * d
                tries += 1
            if not s_new.min() > 0:
                return None
        U_new = U - alpha * x
        s_new = A @ U_new - b
        if not s_new.min() > 0:
            if switch is not None:  # undo the switch; keep the last strictly feasible U
                _switch(qp, ws, b, p, switch[1])
            return U, None, alpha, 0
        return U_new, s_new, alpha, int(switch is not None)

    def _switch_step(self, qp: QpData, s: np.ndarray, nd: np.ndarray, ratio: np.ndarray,
                     i_min: int, r: int, alpha_d2: float):
        """Eq. 3.19-3.21: (alpha, group, flipped slacks s', slopes d') if switching the first
        binding passivity group gives the longer step, else None. nd = -A dU; i_min is the first
        row with the smallest step bound, a passivity row (else switching cannot help), so
        its group is the candidate pc, the first group with the smallest alpha*.

        With q = p (A_plus U - b_var) the current slack is s = q - b_const and the flipped one
        s' = -q - b_const = -s - 2 b_const, d' = -A dU = nd: no extra matrix products. The r
        rows of the candidate are handled as Python floats (cheaper than numpy calls at r = 4).
        Overwrites the candidate's entries of ratio."""
        eta = self.eta
        pc = i_min // r
        a_pc = float(ratio[i_min])
        if not a_pc < _INF:
            return None
        r0 = pc * r
        r1 = r0 + r
        ratio[r0:r1] = _INF
        alpha_bar = float(_min(ratio))  # the bound over every other row
        if alpha_bar <= a_pc:
            return None  # another constraint blocks first: switching cannot lengthen the step
        sf = [-sj - 2.0 * bj for sj, bj in zip(s[r0:r1].tolist(), qp.b_const[r0:r1].tolist(),
                                                 strict=True)]
        df = nd[r0:r1].tolist()
        lo_sw, hi_sw = 0.0, _INF
        for sj, dj in zip(sf, df, strict=True):
            if sj <= 0:  # I^nu
                if dj <= 0:
                    return None  # a violated row never becomes satisfied along dU
                lo_sw = max(lo_sw, -sj / dj)
            elif dj < 0:  # I^sigma rows that tighten
                hi_sw = min(hi_sw, -sj / dj)
        up1 = min(eta * hi_sw, eta * alpha_bar, 1.0)
        if up1 > lo_sw * (1 + 1e-9) and up1 > alpha_d2:
            return up1, pc, sf, df
        return None


def _switch(qp: QpData, ws: _Work, b: np.ndarray, p: np.ndarray, pc: int) -> None:
    """Eq. 3.18 on group pc: A <- -A, db <- -db on its rows, p_pc <- -p_pc."""
    r = ws.r
    rows = slice(pc * r, pc * r + r)
    ws.flip(pc)
    b[rows] = qp.b_const[rows] - p[pc] * qp.b_var[rows]
    p[pc] = -p[pc]
