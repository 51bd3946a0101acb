"""Straightforward reference implementations of one MPC cycle (QP build and Algorithm 2).

Plain-numpy versions of :meth:`MpcFormulation.qp` (without road preview) and
:meth:`InteriorPointSolver.solve`: the optimised production code is checked against them
(tests/controller/test_ipm_reference.py: same U within 1e-9 relative), and
``truck-hil bench controller`` times them in the same run as the baseline of the speed-up
(solver ``mpc-ref``). The controller never uses them.

Equation readings are those of controller/mpc/formulation.py and controller/mpc/ipm.py.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.linalg import lapack

from controller.mpc.controller import MpcController
from controller.mpc.formulation import MpcFormulation, QpData
from controller.mpc.ipm import InteriorPointSolver, SolveResult
from plant.params import TruckParams
from plant.state import DEFL_RATE


def reference_qp(f: MpcFormulation, x: np.ndarray, u_prev_n: np.ndarray,
                 v_meas: np.ndarray | None = None, z: np.ndarray | None = None) -> QpData:
    """One cycle's QP built in plain numpy (no preview): the reference of MpcFormulation.qp.

    Args:
        f: the formulation whose precomputed matrices are used.
        x: (22,) measured relative state, SI.
        u_prev_n: (4,) previous command / u_max.
        v_meas: (4,) measured damper velocity, m/s (None: the box at the predicted one only).
        z: (n_internal,) the controller's internal states (None: zeros).
    """
    st = f.settings
    x = np.asarray(x, dtype=float)
    if f.n_internal:
        x = np.concatenate([x, np.zeros(f.n_internal) if z is None else z])
    x0 = f.A_tau @ x + f.B_tau @ u_prev_n  # Eq. 3.1
    v0 = x0[DEFL_RATE]
    box_lo, box_hi = _u0_box(f, v0, v_meas)
    U0, p = _passive_emulation(f, x0, box_lo, box_hi)
    g = f.F.T @ x0
    b_var = f.Bvx @ x0
    b_const = f.b_const
    slack = np.repeat(p, f.rows_per_group) * (f.A_plus @ U0 - b_var) - b_const
    bad = slack <= 1e-9
    if np.any(bad):
        b_const = b_const.copy()
        b_const[bad] += (slack[bad] - 1e-9) / st.eta
    y_def = f.Md_all @ np.concatenate([x0, U0])
    near = np.flatnonzero(y_def <= -st.kappa * f.d_rs)
    near = near[near >= 4]
    if near.size > st.rs_rows_max:
        near = near[np.argsort(y_def[near] + f.d_rs[near])[:st.rs_rows_max]]
    A_rs = f.MdU[near]
    b_rs = -f.d_rs[near] - f.Mdx[near] @ x0
    if near.size:
        v_rs = float(np.min(A_rs @ U0 - b_rs))
        if v_rs <= 1e-9:
            b_rs = b_rs + (min(0.0, v_rs) - 1e-9) / st.eta
    return QpData(H=f.H, g=g, A_plus=f.A_plus, b_const=b_const, b_var=b_var,
                  p=p, rows_per_group=f.rows_per_group, box_lo=box_lo, box_hi=box_hi,
                  A_rs=A_rs, b_rs=b_rs, rs_index=near, U0=U0, x0=x0, v0=v0)


def _u0_box(f: MpcFormulation, v_pred: np.ndarray, v_meas: np.ndarray | None
            ) -> tuple[np.ndarray, np.ndarray]:
    wmin = f.settings.min_box_width
    v = v_pred if v_meas is None else np.concatenate([v_pred, v_meas])
    sv = np.abs(v)
    lo_m = f._cmin_n * sv
    if f.settings.u0_region == "exact":  # libm's tanh, as the formulation and the C
        reg, um = f.region, f.u_max
        th = np.array([math.tanh(x) for x in (reg.c_max / reg.f_max) * sv])
        hi_m = np.maximum((reg.f_max / um) * th - f.settings.u0_margin / um, lo_m)
    else:
        hi_m = np.minimum(np.min((f._chord_a - f.settings.overlap)
                                 + f._chord_b * sv[:, None], axis=1), f._cap_n)
    pos = v >= 0
    lo = np.where(pos, -hi_m, lo_m)
    hi = np.where(pos, -lo_m, hi_m)
    if v_meas is not None:
        lo_i, hi_i = np.maximum(lo[:4], lo[4:]), np.minimum(hi[:4], hi[4:])
        ok = hi_i - lo_i >= wmin
        lo, hi = np.where(ok, lo_i, lo[4:]), np.where(ok, hi_i, hi[4:])
    narrow = hi - lo < wmin
    if np.any(narrow):
        mid = 0.5 * (lo + hi)
        lo, hi = np.where(narrow, mid - wmin / 2, lo), np.where(narrow, mid + wmin / 2, hi)
    return lo, hi


def _passive_emulation(f: MpcFormulation, x0: np.ndarray, box_lo: np.ndarray,
                       box_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w = box_hi - box_lo
    u0 = np.clip(-f.b_pass_n * x0[11:15], box_lo + 0.05 * w, box_hi - 0.05 * w)
    U1 = f._K_x @ x0 + f._K_u @ u0
    v = f.Mvx[4:] @ x0 + f.MvU[4:, :4] @ u0 + f.MvU[4:, 4:] @ U1
    side = np.where(v >= 0, 1.0, -1.0)
    sv = side * v
    lo = f._cmin_n * sv - f.settings.overlap
    hi = np.minimum(np.min(f._chord_a + f._chord_b * sv[:, None], axis=1), f._cap_n)
    mag = -side * U1
    ww = hi - lo
    if np.all(mag > lo + 0.05 * ww) and np.all(mag < hi - 0.05 * ww):
        return np.concatenate([u0, U1]), side
    st, inner, um = f.settings, f.inner, f.u_max
    nu = st.nu
    U = np.zeros(f.n_u)
    U[:4] = u0
    p = np.ones(4 * (nu - 1))
    base = f.Mvx @ x0
    for k in range(1, nu):
        sl = slice(4 * k, 4 * k + 4)
        v = base[sl] + f.MvU[sl, :4 * k] @ U[:4 * k]
        side = np.where(v >= 0, 1.0, -1.0)
        s = side * v
        lo = inner.c_min * s / um - st.overlap
        hi = np.minimum(inner.upper(s) / um + st.overlap, inner.cap / um)
        w = hi - lo
        mag = np.clip(f.b_pass_n * s, lo + 0.05 * w, hi - 0.05 * w)
        U[sl] = -side * mag
        p[4 * (k - 1):4 * k] = side
    return U, p


class ReferenceInteriorPointSolver(InteriorPointSolver):
    """Algorithm 2 in plain numpy: A and b rebuilt with all_rows(), temporaries everywhere."""

    name = "ipm-reference"

    def solve(self, qp: QpData, time_budget_s: float | None = None) -> SolveResult:
        """Algorithm 2 on ``qp``, as InteriorPointSolver.solve (``time_budget_s`` in s)."""
        t0 = time.perf_counter()
        deadline = None if time_budget_s is None else t0 + time_budget_s
        eta, mu = self.eta, self.mu
        A, b = qp.all_rows()
        r = qp.rows_per_group
        n_pass = qp.A_plus.shape[0]
        n_groups = n_pass // r
        p = qp.p.copy()
        U = qp.U0.copy()
        H2, g2 = 2.0 * qp.H, 2.0 * qp.g
        s = A @ U - b
        if not np.all(s > 0):
            return SolveResult(U, 0, "failed", time.perf_counter() - t0, p=p)
        ratio = np.empty_like(s)
        status, it, switches = "ok", 0, 0
        while it < self.n_max:
            if deadline is not None and time.perf_counter() >= deadline:
                status = "budget"
                break
            inv = 1.0 / s
            Aw = A * inv[:, None]
            grad = H2 @ U + g2 - mu * (A.T @ inv)
            hess = H2 + mu * (Aw.T @ Aw)
            _, dU, info = lapack.dposv(hess, -grad)  # Eq. 3.14 by Cholesky
            if info != 0:
                status = "failed"
                break
            d = A @ dU
            neg = d < 0
            ratio.fill(np.inf)
            ratio[neg] = -s[neg] / d[neg]
            alpha = min(eta * float(ratio.min()), 1.0)
            switch = None
            if self.switching and n_groups and alpha < 1.0:
                switch = self._ref_switch_step(qp, s, d, ratio, n_groups, r, n_pass, alpha)
            if switch is not None:
                alpha_sw, pc, sf, df = switch
                rows = slice(pc * r, pc * r + r)
                s_new = s + alpha_sw * d
                s_new[rows] = sf + alpha_sw * df
                if s_new.min() > 0:
                    A[rows] *= -1.0
                    b[rows] = qp.b_const[rows] - p[pc] * qp.b_var[rows]
                    p[pc] = -p[pc]
                    switches += 1
                    alpha = alpha_sw
                else:
                    switch = None
            if switch is None:
                s_new = s + alpha * d
                tries = 0
                while not s_new.min() > 0 and tries < 30:
                    alpha *= 0.5
                    s_new = s + alpha * d
                    tries += 1
                if not s_new.min() > 0:
                    status = "failed"
                    break
            U_new = U + alpha * dU
            s_new = A @ U_new - b
            if not s_new.min() > 0:
                if switch is not None:
                    A[rows] *= -1.0
                    p[pc] = -p[pc]
                    b[rows] = qp.b_const[rows] + p[pc] * qp.b_var[rows]
                    switches -= 1
                break
            U, s = U_new, s_new
            it += 1
            mu *= self.mu_decrease
            if self.tol > 0 and alpha * float(np.max(np.abs(dU))) < self.tol:
                break
        return SolveResult(U, it, status, time.perf_counter() - t0, switches=switches,
                           objective=qp.objective(U), p=p)

    def _ref_switch_step(self, qp: QpData, s: np.ndarray, d: np.ndarray, ratio: np.ndarray,
                     n_groups: int, r: int, n_pass: int, alpha_d2: float):
        eta = self.eta
        grp = ratio[:n_pass].reshape(n_groups, r).min(axis=1)
        pc = int(np.argmin(grp))
        a_pc = float(grp[pc])
        if not a_pc < np.inf:
            return None
        alpha_bar = float(np.partition(grp, 1)[1]) if n_groups > 1 else np.inf
        if ratio.size > n_pass:
            alpha_bar = min(alpha_bar, float(ratio[n_pass:].min()))
        if alpha_bar <= a_pc:
            return None
        rows = slice(pc * r, pc * r + r)
        sf = -s[rows] - 2.0 * qp.b_const[rows]
        df = -d[rows]
        viol = sf <= 0
        lo_sw, hi_sw = 0.0, np.inf
        for j in range(r):
            if viol[j]:
                if df[j] <= 0:
                    return None
                lo_sw = max(lo_sw, -sf[j] / df[j])
            elif df[j] < 0:
                hi_sw = min(hi_sw, -sf[j] / df[j])
        up1 = min(eta * hi_sw, eta * alpha_bar, 1.0)
        if up1 > lo_sw * (1 + 1e-9) and up1 > alpha_d2:
            return up1, pc, sf, df
        return None


class ReferenceFormulation(MpcFormulation):
    """An MpcFormulation (its precomputed data shared, not copied) whose qp() is reference_qp."""

    def __init__(self, f: MpcFormulation) -> None:  # noqa: D107 (shares f's attributes)
        self.__dict__.update(f.__dict__)

    def qp(self, x: np.ndarray, u_prev_n: np.ndarray, v_meas: np.ndarray | None = None,
           z: np.ndarray | None = None, road: np.ndarray | None = None) -> QpData:
        """:func:`reference_qp` of x, u_prev_n, v_meas, z (ValueError for ``road``, preview)."""
        if road is not None or self.n_preview:
            raise ValueError("the reference QP build has no road preview (MpcSettings.preview_s)")
        return reference_qp(self, x, u_prev_n, v_meas, z)


def reference_controller(params: TruckParams, design_params: TruckParams | None = None,
                         **kwargs) -> MpcController:
    """MpcController (interior-point path) running the reference QP build and solver.

    Args:
        params: the truck (plant) parameters.
        design_params: the design model's truck (None: the loaded one).
        **kwargs: as MpcController (settings, time_budget_s, ...).

    Returns:
        The controller, named ``mpc-ref``.
    """
    ctrl = MpcController(params, design_params, solver="ipm", **kwargs)
    st = ctrl.settings
    ctrl.formulation = ReferenceFormulation(ctrl.formulation)
    ctrl.solver = ReferenceInteriorPointSolver(mu=st.mu, eta=st.eta, n_max=st.n_max)
    ctrl.name = "mpc-ref"
    return ctrl
