"""The MPC problem of thesis Section 3.1, condensed onto the input sequence U (dense approach).

Everything that does not depend on the measured state is computed once in
:class:`MpcFormulation` (start-up); :meth:`MpcFormulation.qp` then builds one cycle's QP from
the state with a handful of small matrix-vector products (Ny does not enter the per-cycle cost
except through one pass over the predicted deflections for the rattle-space selection).

Readings of the garbled equations:

* Eq. 3.1  x^0_i = A^(tau_c, c_b=0) x_i + B_u^(tau_c, 0) u_{i-1}: the state when u_i starts to
  act (t_i + tau_c), from the measured state and the previous command (acting until then).
* Eq. 3.2  x_{i+k} = A^(Ts, c_b,k) x_{i+k-1} + B_u^(Ts, c_b,k) u_{i+k-1}, c_b,k = 0 for
  k = 1..Nu (semi-active: damping only from the optimised forces) and 1 for k > Nu (the passive
  truck with u = 0 beyond the input horizon). We predict k = 0..Ny-1; outputs use the C, D of the
  system in force at step k (the chassis acceleration rows depend on c_b).
* Eq. 3.3-3.4  Y = M_x x^0 + M_U U (+ M_R R, r = 0: no preview); never stacked per cycle: the
  objective only needs H and F below, the constraints only the deflection and velocity rows.
* Eq. 3.7-3.9  V = sum_k y_k^T Q_y^2 y_k + sum_k u_k^T Q_u^2 u_k (the weights of Table B.1 are
  squared, "Q_Y^2"); dropping constants: V = U^T H U + 2 g^T U with
  H = Q_U^2 + M_U^T Q_Y^2 M_U and g = F^T x^0, F = M_x^T Q_Y^2 M_U.
* Eq. 3.5  rattle space, compression only: y_1-4 >= -d_rs.
* Eq. 3.6  switched linear passivity constraints, one side p in {+1, -1} per damper and step:
  rows  p (alpha u_l + beta v_l) + gamma >= 0  with v_l the predicted damper velocity (affine in
  U). We use an INNER approximation of plant.damper_region: lower limit |u| >= c_min |v|, chords
  under the concave upper limit f_max tanh(c_max|v|/f_max) and a cap at the last chord node, so
  every point of side p is a realisable force. For k >= 1 the rows are widened by a small overlap
  eps (Fig. 3.3's overlap, so that v = 0 is strictly feasible); those inputs are never sent. For
  k = 0 (the sent input) the velocity is known from Eq. 3.1, the rows reduce to an exact box and we
  intersect it with the box at the measured velocity, so the command is passive for both (when
  the intersection is empty, i.e. the velocity changes sign within tau_c, the measured one wins).
* Eq. 3.15-3.16  passive emulation U^0 = -b_pass Y_dDelta^0 over the input horizon, solved by
  forward substitution (velocity at step k depends on inputs before k only) and kept strictly
  inside the constraints (clamped where the passive force would leave the damper's region).
* Lift-off rows (ours, Eq. 3.22-3.25 applied to the tyre outputs y9-12): y_t,k >= -L_t, L_t =
  settings.liftoff[t] x the tyre's static load, where the prediction from U^0 comes within
  kappa L_t, the deepest ``liftoff_rows_max`` per tyre, loosened like Eq. 3.25; appended to the
  rattle rows (rs_index from LIFTOFF_INDEX0) in the slots of ``rs_rows_max`` they leave.
* Eq. 3.22-3.25  adaptive rattle-space rows: only where the prediction from U^0 comes within
  kappa*d_rs, at most ``rs_rows_max`` (the deepest), and loosened as b_RS <- b_RS + (1/eta)
  min(0, v_RS) (v_RS = smallest slack at U^0) so U^0 is strictly feasible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.design_model import (
    N_OUTPUTS,
    Y_TIRE,
    DesignModel,
    Maxima,
    StateSpace,
)
from controller.mpc.augment import pad_outputs, with_iso_filters, with_lag
from controller.mpc.prediction import prediction_model
from controller.mpc.preview import discretise_input as _discretise_input
from controller.mpc.preview import preview_steps, road_columns
from controller.mpc.settings import MpcSettings
from plant.damper_region import PassivityRegion
from plant.state import DEFL, DEFL_RATE

LIFTOFF_INDEX0 = 1 << 30  # QpData.rs_index of lift-off row j: LIFTOFF_INDEX0 + j


@dataclass(frozen=True)
class InnerRegion:
    """Polyhedral inner approximation of a PassivityRegion in (|v|, |u|), SI units.

    |u| >= c_min |v|;  |u| <= a_j + b_j |v| (chords of the concave upper limit);  |u| <= cap.
    """

    c_min: float
    a: np.ndarray  # (m,) N
    b: np.ndarray  # (m,) N*s/m
    cap: float  # N

    @classmethod
    def from_region(cls, region: PassivityRegion, fractions: tuple[float, ...]) -> InnerRegion:
        """Inner region of ``region``: chords from v = 0 to nodes F(v_j)/f_max = ``fractions``."""
        fr = np.asarray(fractions, dtype=float)
        v = np.concatenate([[0.0], region.f_max / region.c_max * np.arctanh(fr)])
        F = region.f_max * np.tanh(region.c_max * v / region.f_max)
        b = np.diff(F) / np.diff(v)
        a = F[:-1] - b * v[:-1]
        return cls(c_min=region.c_min, a=a, b=b, cap=float(F[-1]))

    def upper(self, speed: np.ndarray) -> np.ndarray:
        """Largest admissible |u| (N) at |v| = ``speed`` (m/s, any shape: the result's)."""
        s = np.asarray(speed, dtype=float)[..., None]
        return np.minimum(np.min(self.a + self.b * s, axis=-1), self.cap)

    def box(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed (lo, hi) bounds (N, shape of v) at velocity ``v`` (m/s); lo > hi: none fits."""
        v = np.asarray(v, dtype=float)
        s = np.abs(v)
        lo_m, hi_m = self.c_min * s, self.upper(s)
        sign = np.where(v >= 0, -1.0, 1.0)
        lo = np.where(sign > 0, lo_m, -hi_m)
        hi = np.where(sign > 0, hi_m, -lo_m)
        return lo, hi


def _box_at(v: float, cmin: float, cap: float, chords: list[tuple[float, float]],
            exact: tuple[float, float, float] | None) -> tuple[float, float]:
    """(lo, hi) of u_0 at damper velocity ``v`` (m/s), normalised force, on the passive side:
    |u| in [c_min |v|, min(chords, cap)] (the inner region), or with ``exact`` = (f_max,
    c_max / f_max, margin) (normalised, s/m, normalised) the upper limit f_max tanh(c_max |v| /
    f_max) - margin, not below the lower one (``MpcFormulation.u0_box``)."""
    sv = abs(v)
    lo_m = cmin * sv
    if exact is None:
        hi_m = cap
        for a, b in chords:
            c = a + b * sv
            if c < hi_m:
                hi_m = c
    else:
        hi_m = exact[0] * math.tanh(exact[1] * sv) - exact[2]
        if hi_m < lo_m:
            hi_m = lo_m
    return (-hi_m, -lo_m) if v >= 0 else (lo_m, hi_m)


@dataclass
class QpData:
    """One cycle's QP in the normalised input U (nu*4,): min U^T H U + 2 g^T U, s.t. rows >= 0.

    Passivity rows (steps k >= 1, group = (k, l)): p_g * (A_plus U - b_var) - gamma >= 0, i.e.
    A = p A_plus, b = gamma_neg + p b_var with b_const = -gamma (Eq. 3.17-3.18 split).
    Box rows for u_0: box_lo <= U[:4] <= box_hi. Rattle rows: A_rs U >= b_rs.
    """

    H: np.ndarray
    g: np.ndarray
    A_plus: np.ndarray  # (n_pass_rows, n_u), fixed
    b_const: np.ndarray  # (n_pass_rows,)
    b_var: np.ndarray  # (n_pass_rows,), state dependent, flips with p
    p: np.ndarray  # (n_groups,) +-1
    rows_per_group: int
    box_lo: np.ndarray  # (4,)
    box_hi: np.ndarray  # (4,)
    A_rs: np.ndarray  # (n_rs, n_u)
    b_rs: np.ndarray  # (n_rs,)
    rs_index: np.ndarray  # (n_rs,) flat index k*4 + l of each rattle row
    U0: np.ndarray  # strictly feasible initial point (passive emulation)
    x0: np.ndarray  # predicted state at t_i + tau_c (Eq. 3.1)
    v0: np.ndarray  # (4,) predicted damper velocity of u_0, m/s

    @property
    def n_u(self) -> int:
        """Number of QP variables, 4 Nu."""
        return self.H.shape[0]

    def passivity_rows(self, p: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) of the passivity rows A U >= b at side pattern ``p`` (n_groups,); None: self.p."""
        p = self.p if p is None else p
        pr = np.repeat(p, self.rows_per_group)
        return pr[:, None] * self.A_plus, self.b_const + pr * self.b_var

    def all_rows(self, p: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(A (m, n_u), b (m,)) of every row A U >= b: passivity at ``p``, u_0 box (8), rattle."""
        A_sa, b_sa = self.passivity_rows(p)
        n = self.n_u
        E = np.eye(n)[:4]
        A = np.vstack([A_sa, E, -E, self.A_rs])
        b = np.concatenate([b_sa, self.box_lo, -self.box_hi, self.b_rs])
        return A, b

    def objective(self, U: np.ndarray) -> float:
        """U^T H U + 2 g^T U at ``U`` (n_u,): Eq. 3.9 without its constant terms."""
        return float(U @ self.H @ U + 2 * self.g @ U)


class MpcFormulation:
    """Start-up precomputation of the condensed MPC (Section 3.1) for one design model."""

    def __init__(self, model: DesignModel, region: PassivityRegion,
                 settings: MpcSettings | None = None) -> None:
        model = prediction_model(model, settings or MpcSettings())  # tail law, road (ours)
        self.model = model
        self.region = region
        self.settings = st = settings or MpcSettings()
        self.maxima: Maxima = model.maxima
        self.u_max = self.maxima.u
        self.inner = InnerRegion.from_region(region, st.chord_fractions)
        self.n_u = 4 * st.nu
        sys0, sysp, road0, roadp = self._systems()
        self._discretise(sys0, sysp, road0, roadp)
        rows = self._condense(sys0, road0, roadp)
        self.n_outputs = N_OUTPUTS
        self._passivity_groups(rows)
        self.A_plus, self.Bvx, self.b_const = self._passivity_rows()
        self.n_groups = self.A_plus.shape[0] // self.rows_per_group
        d_rs = np.array([model.params.suspension.rattle_compression_front] * 2
                        + [model.params.suspension.rattle_compression_rear] * 2) - st.rs_margin
        self.d_rs = np.tile(d_rs, st.ny)
        self.b_pass_n = model.b_pass / self.u_max  # passive coefficient, normalised force/(m/s)
        self._closed_form_tail()
        self._cycle_helpers()

    def _systems(self) -> tuple[StateSpace, StateSpace, tuple, tuple]:
        """The prediction systems at sample 0 and of the tail (normalised; with the damper lag,
        the ISO filters or padded outputs) and their road-force input columns (E, D_r)."""
        model, st = self.model, self.settings
        sys0, sysp = model.normalised(0.0), model.normalised(1.0)
        self.tau_lag = tau = model.params.dampers.time_constant if st.damper_lag else 0.0
        if tau > 0:
            if st.tau_c > st.ts:
                raise ValueError("MpcSettings: damper_lag needs tau_c <= ts")
            sys0, sysp = with_lag(sys0, tau), with_lag(sysp, tau)
        # road-force input columns (preview, controller/mpc/preview.py): (E, D_r) per system
        road0 = road_columns(model, sys0, st.iso_filters, with_iso_filters)
        roadp = road_columns(model, sysp, st.iso_filters, with_iso_filters)
        if st.iso_filters:
            sys0, sysp = with_iso_filters(sys0), with_iso_filters(sysp)
        else:
            sys0, sysp = pad_outputs(sys0), pad_outputs(sysp)
        self.nx = nx = sys0.A.shape[0]  # 22 (+4 damper lag states) (+9 ISO filter states)
        self.n_internal = nx - 22  # states the controller tracks itself (not measured)
        self.n_preview = npv = preview_steps(st)  # road-force blocks of R, 4 each
        self.n_road_in = nr = 4 * (npv + 1) if npv else 0
        self.nxe = nx + nr  # x0 extended by R (the preview as known "initial state")
        return sys0, sysp, road0, roadp

    def _discretise(self, sys0: StateSpace, sysp: StateSpace, road0: tuple,
                    roadp: tuple) -> None:
        """Eq. 3.1-3.2: the delay step tau_c, the rest of the cycle, whole cycles (input and
        tail systems) and their road-force inputs."""
        st, nx, npv = self.settings, self.nx, self.n_preview
        self.A_tau, self.B_tau = sys0.discretise(st.tau_c)  # Eq. 3.1
        self.E_tau = self.E0 = self.Ep = np.zeros((nx, 4))
        self.Dr0, self.Drp = road0[1], roadp[1]  # outputs' direct road-force terms
        if npv:
            self.E_tau = _discretise_input(sys0.A, road0[0], st.tau_c)
            self.E0 = _discretise_input(sys0.A, road0[0], st.ts)
            self.Ep = _discretise_input(sysp.A, roadp[0], st.ts)
        # rest of the cycle after the new command starts to act (for the internal states)
        self._A_rest: np.ndarray = np.eye(nx)
        self._B_rest: np.ndarray = np.zeros((nx, 4))
        if st.tau_c < st.ts:
            self._A_rest, self._B_rest = sys0.discretise(st.ts - st.tau_c)
        # one whole cycle's response to a road force held over it (t_{i-1} -> t_i)
        self.E_cycle = self._A_rest @ self.E_tau
        if npv and st.tau_c < st.ts:
            self.E_cycle = self.E_cycle + _discretise_input(sys0.A, road0[0], st.ts - st.tau_c)
        self.A0, self.B0 = sys0.discretise(st.ts)  # Eq. 3.2, k <= Nu
        self.Ap, _ = sysp.discretise(st.ts)  # Eq. 3.2, k > Nu (u = 0)
        self.C0, self.D0, self.Cp = sys0.C, sys0.D, sysp.C

    def _condense(self, sys0: StateSpace, road0: tuple,
                  roadp: tuple) -> dict[str, np.ndarray]:
        """Condensed prediction (Eq. 3.3-3.4), accumulated step by step; never stored per
        cycle. Sets H, F, the deflection rows (Eq. 3.22) and the damper-velocity rows over the
        input horizon (Eq. 3.15); returns the rows the passivity groups pick from (velocity
        and lagged force of steps 1..Nu, and the velocity rows). With preview, Phi maps the
        extended x0e = [x0, R]: R's block 1 + k is the road force of step k (held from the
        last block on, Eq. P.1), so every x0 matrix gets R's columns and the per-cycle products
        stay the same."""
        st, nx, nxe, n_u, npv = self.settings, self.nx, self.nxe, self.n_u, self.n_preview
        nu, ny = st.nu, st.ny
        w2 = np.concatenate([st.weights.outputs(), st.weights.iso_outputs()]) ** 2
        Phi = np.eye(nx, nxe)
        Gam = np.zeros((nx, n_u))
        H = np.eye(n_u) * st.weights.u**2
        F = np.zeros((nxe, n_u))
        Mdx = np.zeros((4 * ny, nxe))  # deflection rows (Eq. 3.22)
        MdU = np.zeros((4 * ny, n_u))
        Mvx = np.zeros((4 * nu, nxe))  # damper-velocity rows over the input horizon (Eq. 3.15)
        MvU = np.zeros((4 * nu, n_u))
        lag = [i for i, name in enumerate(sys0.state_names) if name.startswith("lag_")]
        Mgx = np.zeros((4 * nu, nxe))  # steps 1..Nu: damper velocity and lagged force rows
        MgU = np.zeros((4 * nu, n_u))
        Mwx = np.zeros((4 * nu, nxe))
        MwU = np.zeros((4 * nu, n_u))
        tyres, nt = self._liftoff_tyres()
        Mtx = np.zeros((len(tyres) * nt, nxe))  # tyre rows of steps 1..nt, step-major
        MtU = np.zeros((len(tyres) * nt, n_u))
        for k in range(ny):
            blk = nx + 4 * (1 + min(k, npv - 1))  # R columns of step k's road force
            if 1 <= k <= nu:
                sl = slice(4 * k - 4, 4 * k)
                Mgx[sl], MgU[sl] = Phi[DEFL_RATE], Gam[DEFL_RATE]
                if lag:
                    Mwx[sl], MwU[sl] = Phi[lag], Gam[lag]
            if k < nu:
                C, D = self.C0, self.D0
                Eu = np.zeros((4, n_u))
                Eu[:, 4 * k:4 * k + 4] = np.eye(4)
                My_x, My_U = C @ Phi, C @ Gam + D @ Eu
                if npv:
                    My_x[:, blk:blk + 4] += road0[1]
                Mvx[4 * k:4 * k + 4], MvU[4 * k:4 * k + 4] = Phi[DEFL_RATE], Gam[DEFL_RATE]
            else:
                C = self.Cp
                My_x, My_U = C @ Phi, C @ Gam
                if npv:
                    My_x[:, blk:blk + 4] += roadp[1]
            if 1 <= k <= nt:
                rows_k = slice(len(tyres) * (k - 1), len(tyres) * k)
                Mtx[rows_k], MtU[rows_k] = My_x[Y_TIRE][tyres], My_U[Y_TIRE][tyres]
            H += My_U.T @ (w2[:, None] * My_U)
            F += My_x.T @ (w2[:, None] * My_U)
            Mdx[4 * k:4 * k + 4], MdU[4 * k:4 * k + 4] = Phi[DEFL], Gam[DEFL]
            if k < nu:
                Gam = self.A0 @ Gam
                Gam[:, 4 * k:4 * k + 4] += self.B0
                Phi = self.A0 @ Phi
                if npv:
                    Phi[:, blk:blk + 4] += self.E0
            else:
                Gam, Phi = self.Ap @ Gam, self.Ap @ Phi
                if npv:
                    Phi[:, blk:blk + 4] += self.Ep
        self.H = 0.5 * (H + H.T)
        self.F = F
        self.Mdx, self.MdU = Mdx, MdU
        self.Md_all = np.hstack([Mdx, MdU])  # one matvec for the passive deflection prediction
        self.Mvx, self.MvU = Mvx, MvU
        self.Mtx, self.MtU = Mtx, MtU  # normalised tyre force (y / Maxima.tire) rows
        self._Mt_all = np.hstack([Mtx, MtU])
        return {"Mgx": Mgx, "MgU": MgU, "Mwx": Mwx, "MwU": MwU}

    def _liftoff_tyres(self) -> tuple[list[int], int]:
        """The tyres with lift-off rows and the steps they cover (settings.liftoff); sets
        ``liftoff_L`` ((n_tyres * steps,) normalised bound of each row, step-major) and
        ``liftoff_tyres``."""
        st, p = self.settings, self.model.params
        front, rear, _ = p.computed_static_loads()
        static = np.array([front, front, rear, rear]) / 2 * p.gravity  # N per tyre
        lim = np.asarray(st.liftoff, dtype=float) * static
        tyres = [i for i in range(4) if lim[i] > 0]
        nt = min(st.liftoff_steps, st.ny - 1) if tyres else 0
        self.liftoff_tyres = tyres
        self.liftoff_L = np.tile(lim[tyres], nt) / self.maxima.tire
        return tyres, nt

    def _passivity_groups(self, rows: dict[str, np.ndarray]) -> None:
        """What each passivity group constrains, affine in (x0, U): the force f_g and the
        velocity v_g it must be passive at (group g = (k-1)*4 + l)."""
        n_u = self.n_u
        if self.settings.passivity_on == "force":  # the lagged force w_k at v_k, k = 1..Nu
            self.Mfx, self.MfU = rows["Mwx"], rows["MwU"]
            self.Mgx, self.MgU = rows["Mgx"], rows["MgU"]
        else:  # the demand u_k at v_k, k = 1..Nu-1
            E = np.eye(n_u)[4:]
            self.Mfx, self.MfU = np.zeros((n_u - 4, self.nxe)), E
            self.Mgx, self.MgU = self.Mvx[4:], self.MvU[4:]

    def _closed_form_tail(self) -> None:
        """Eq. 3.16 in closed form for steps k >= 1 given u_0:
        (I + b M_v,U) U_1 = -b (M_v,x x0 + M_v,U[:, :4] u_0)  =>  U_1 = K_x x0 + K_u u_0."""
        st, n_u, nu = self.settings, self.n_u, self.settings.nu
        Mvx, MvU = self.Mvx, self.MvU
        bt = np.tile(self.b_pass_n, nu - 1)
        if st.passivity_on == "force":  # f_{k+1} = -b v_{k+1}, k = 1..Nu-1: rows 4.. of G
            G = self.MfU + np.tile(self.b_pass_n, nu)[:, None] * self.MgU
            c = self.Mfx + np.tile(self.b_pass_n, nu)[:, None] * self.Mgx
            self._K_x = np.linalg.solve(G[4:, 4:], -c[4:])
            self._K_u = np.linalg.solve(G[4:, 4:], -G[4:, :4])
        else:
            Mi = np.eye(n_u - 4) + bt[:, None] * MvU[4:, 4:]
            self._K_x = np.linalg.solve(Mi, -bt[:, None] * Mvx[4:])
            self._K_u = np.linalg.solve(Mi, -bt[:, None] * MvU[4:, :4])

    def _cycle_helpers(self) -> None:
        """Per-cycle helpers (same values as computed inline, so the per-cycle results are bit
        for bit those of controller/mpc/reference.py): the region's chords normalised, u_0
        box chords as Python floats, contiguous velocity blocks, the rattle-space threshold,
        rows k >= 1 of Md_all."""
        st, um, inner, n_u = self.settings, self.u_max, self.inner, self.n_u
        self._chord_a = inner.a / um + st.overlap
        self._chord_b = inner.b / um
        self._cmin_n = inner.c_min / um
        self._cap_n = inner.cap / um
        self._neg_b_pass_n = (-self.b_pass_n).tolist()
        self._box_chords = list(zip((self._chord_a - st.overlap).tolist(),
                                    self._chord_b.tolist(), strict=True))
        reg = self.region
        self._u0_exact = (None if st.u0_region == "inner" else
                          (reg.f_max / um, reg.c_max / reg.f_max, st.u0_margin / um))
        self._Mvx_1 = np.ascontiguousarray(self.Mvx[4:])
        self._MvU_10 = np.ascontiguousarray(self.MvU[4:, :4])
        self._MvU_11 = np.ascontiguousarray(self.MvU[4:, 4:])
        self._rs_thr_1 = (-st.kappa * self.d_rs)[4:]
        self._Md_all_1 = self.Md_all[4:]
        self._no_rs = (np.zeros((0, n_u)), np.zeros(0), np.zeros(0, dtype=np.int64))

    def _passivity_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eq. 3.6 on every group: rows p (alpha_j f_g + beta_j v_g) + gamma_j >= 0 (lower,
        chords, cap) with f_g = Mfx x0 + MfU U, v_g = Mgx x0 + MgU U; as (A_plus, Bvx, b_const)
        of QpData (A_plus U - Bvx x0 is the bracket)."""
        st, um, inner = self.settings, self.u_max, self.inner
        alpha = np.concatenate([[-1.0], np.ones(len(inner.a)), [1.0]])
        beta = np.concatenate([[-inner.c_min], inner.b, [0.0]]) / um
        gamma = np.concatenate([[st.overlap], inner.a / um + st.overlap, [inner.cap / um]])
        self.rows_per_group = r = len(alpha)
        n_groups = self.MfU.shape[0]
        A_plus = (alpha[None, :, None] * self.MfU[:, None, :]
                  + beta[None, :, None] * self.MgU[:, None, :]).reshape(n_groups * r, -1)
        Bvx = -(alpha[None, :, None] * self.Mfx[:, None, :]
                + beta[None, :, None] * self.Mgx[:, None, :]).reshape(n_groups * r, -1)
        return A_plus, Bvx, -np.tile(gamma, n_groups)

    def group_velocity(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """(n_groups,) velocity (m/s) each group's side follows at x0 (nxe,) and U (n_u,)."""
        return self.Mgx @ x0 + self.MgU @ U

    # -- per cycle --------------------------------------------------------------------------
    def predict_x0(self, x: np.ndarray, u_prev_n: np.ndarray,
                   z: np.ndarray | None = None, road: np.ndarray | None = None) -> np.ndarray:
        """Eq. 3.1: the state x^0 (nx,) at t_i + tau_c, when u_i starts to act.

        Args:
            x: (22,) measured relative state, SI.
            u_prev_n: (4,) previous command / u_max, acting until t_i + tau_c.
            z: (n_internal,) internal states (road force, damper lag, ISO filters); None: zeros.
            road: (n_road_in,) R (preview only); its block 0 acts over [t_i, t_i + tau_c].
        """
        if self.n_internal:
            x = np.concatenate([x, np.zeros(self.n_internal) if z is None else z])
        x0 = self.A_tau @ x + self.B_tau @ u_prev_n
        if road is not None and self.n_preview:
            x0 += self.E_tau @ road[:4]
        return x0

    def next_internal(self, x0: np.ndarray, u_sent_n: np.ndarray) -> np.ndarray:
        """(n_internal,) internal states at t_{i+1} from x0 = x^0 and u_sent_n (4,) sent / u_max."""
        if not self.n_internal:
            return np.zeros(0)
        return (self._A_rest @ x0[:self.nx] + self._B_rest @ u_sent_n)[22:]

    def u0_box(self, v_pred: np.ndarray, v_meas: np.ndarray | None) -> tuple[np.ndarray,
                                                                               np.ndarray]:
        """(lo, hi) (4,) each, / u_max: bounds of the sent input u_0 (Eq. 3.6 at k = 0).

        The region of ``settings.u0_region`` (the inner one, or the exact upper limit less
        ``u0_margin``) at the predicted velocity v_pred (4,) m/s, intersected with the one at
        the measured velocity v_meas (4,) m/s (that one alone where the intersection is empty,
        i.e. the velocity changes sign within tau_c; None: v_pred only). Computed on Python
        floats (the same IEEE operations as the vectorised form in controller/mpc/reference.py,
        without the numpy call overhead); finite input."""
        wmin = self.settings.min_box_width
        chords, cmin, cap, exact = self._box_chords, self._cmin_n, self._cap_n, self._u0_exact
        vp = np.asarray(v_pred, dtype=float).tolist()
        vm = None if v_meas is None else np.asarray(v_meas, dtype=float).tolist()
        lo_a, hi_a = np.empty(len(vp)), np.empty(len(vp))
        for i, v in enumerate(vp):
            lo, hi = _box_at(v, cmin, cap, chords, exact)
            if vm is not None:  # intersect with the box at the measured velocity
                lo2, hi2 = _box_at(vm[i], cmin, cap, chords, exact)
                lo_i, hi_i = max(lo, lo2), min(hi, hi2)
                lo, hi = (lo_i, hi_i) if hi_i - lo_i >= wmin else (lo2, hi2)
            if hi - lo < wmin:  # widen (the final saturation catches the excess)
                mid = 0.5 * (lo + hi)
                lo, hi = mid - wmin / 2, mid + wmin / 2
            lo_a[i], hi_a[i] = lo, hi
        return lo_a, hi_a

    def passive_emulation(self, x0: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 3.16: (U^0 (n_u,), p (n_groups,) +-1) from x0 (nxe,) and the u_0 box (4,) each.

        u_k = -b_pass v_k with p_k = sign(v_k), strictly inside side p_k of the (overlapped)
        inner region; u_0 strictly inside [box_lo, box_hi]. Closed form when no clamping is
        needed for k >= 1 (the usual case), else forward substitution."""
        # u0 = clip(-b_pass v0, lo + 0.05 w, hi - 0.05 w), w = hi - lo, on Python floats
        u0 = np.array([min(max(nb * v, lo + 0.05 * (hi - lo)), hi - 0.05 * (hi - lo))
                       for nb, v, lo, hi in zip(self._neg_b_pass_n, x0[11:15].tolist(),
                                                box_lo.tolist(), box_hi.tolist(), strict=True)])
        if self.settings.passivity_on == "force":
            return self._passive_emulation_force(x0, u0)
        U1 = self._K_x @ x0
        U1 += self._K_u @ u0
        v = self._Mvx_1 @ x0
        v += self._MvU_10 @ u0
        v += self._MvU_11 @ U1
        pos = v >= 0
        side = np.where(pos, 1.0, -1.0)
        sv = np.abs(v)  # = side * v
        lo = self._cmin_n * sv
        lo -= self.settings.overlap
        hi = (self._chord_a + self._chord_b * sv[:, None]).min(axis=1)
        np.minimum(hi, self._cap_n, out=hi)
        mag = np.where(pos, -U1, U1)  # = -side * U1
        ww = hi - lo
        ww *= 0.05
        if (mag > lo + ww).all() and (mag < hi - ww).all():
            U = np.empty(self.n_u)
            U[:4] = u0
            U[4:] = U1
            return U, side
        return self._passive_emulation_loop(x0, u0)

    def _limits(self, v: np.ndarray, frac: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(side, lo, hi) at velocities v: side = sign(v), the overlapped inner region's
        magnitude limits (normalised) shrunk by frac of its width on both ends."""
        side = np.where(v >= 0, 1.0, -1.0)
        sv = np.abs(v)
        lo = self._cmin_n * sv - self.settings.overlap
        hi = np.minimum((self._chord_a + self._chord_b * sv[:, None]).min(axis=1), self._cap_n)
        w = frac * (hi - lo)
        return side, lo + w, hi - w

    def _group_margins(self, x0: np.ndarray, U: np.ndarray, frac: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(side, magnitude, lo, hi) of every group at U: side = sign(v_g), magnitude
        -side f_g and the limits of _limits."""
        side, lo, hi = self._limits(self.Mgx @ x0 + self.MgU @ U, frac)
        return side, -side * (self.Mfx @ x0 + self.MfU @ U), lo, hi

    def _passive_emulation_force(self, x0: np.ndarray, u0: np.ndarray
                                 ) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 3.16 for passivity_on='force': the lagged force follows -b_pass v from step 2 on
        (w_1 is fixed by x0 and u_0), closed form; where a group's force leaves its region,
        forward substitution that clamps each step's target force into the region."""
        U = np.empty(self.n_u)
        U[:4] = u0
        U[4:] = self._K_x @ x0 + self._K_u @ u0
        side, mag, lo, hi = self._group_margins(x0, U, 0.05)
        if (mag[4:] > lo[4:]).all() and (mag[4:] < hi[4:]).all():
            return U, side
        for k in range(1, self.settings.nu):
            g = slice(4 * k, 4 * k + 4)  # the groups of step k + 1, moved by u_k
            cols = slice(4 * k, 4 * k + 4)
            U[cols] = 0.0
            fb = self.Mfx[g] @ x0 + self.MfU[g] @ U
            vb = self.Mgx[g] @ x0 + self.MgU[g] @ U
            Gf, Gv = self.MfU[g, cols], self.MgU[g, cols]
            bp = self.b_pass_n
            u_k = np.linalg.solve(Gf + bp[:, None] * Gv, -(fb + bp * vb))
            sd, lo_k, hi_k = self._limits(vb + Gv @ u_k, 0.05)
            target = -sd * np.clip(-sd * (fb + Gf @ u_k), lo_k, hi_k)
            U[cols] = np.linalg.solve(Gf, target - fb)
        side, _, _, _ = self._group_margins(x0, U, 0.0)
        return U, side

    def _passive_emulation_loop(self, x0: np.ndarray, u0: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray]:
        """Forward substitution of Eq. 3.16 with clamping into the region at every step.

        The velocity of step k is one small product with the inputs before k; the clamping of
        the four dampers is done on Python floats (the operations of the vectorised form in
        controller/mpc/reference.py, in the same order)."""
        st, inner, um = self.settings, self.inner, self.u_max
        nu, overlap, c_min = st.nu, st.overlap, inner.c_min
        chords = list(zip(inner.a.tolist(), inner.b.tolist(), strict=True))
        cap, cap_n = inner.cap, inner.cap / um
        b_pass = self.b_pass_n.tolist()
        U = np.zeros(self.n_u)
        U[:4] = u0
        p = np.ones(4 * (nu - 1))
        base = self.Mvx @ x0
        for k in range(1, nu):
            sl = slice(4 * k, 4 * k + 4)
            v = base[sl] + self.MvU[sl, :4 * k] @ U[:4 * k]
            u_k, p_k = [], []
            for vl, bl in zip(v.tolist(), b_pass, strict=True):
                side = 1.0 if vl >= 0 else -1.0
                sv = side * vl  # >= 0
                lo = c_min * sv / um - overlap
                upper = min(min(a + b * sv for a, b in chords), cap)  # InnerRegion.upper
                hi = min(upper / um + overlap, cap_n)
                w = hi - lo
                mag = min(max(bl * sv, lo + 0.05 * w), hi - 0.05 * w)  # clip
                u_k.append(-side * mag)
                p_k.append(side)
            U[sl] = u_k
            p[4 * (k - 1):4 * k] = p_k
        return U, p

    def qp(self, x: np.ndarray, u_prev_n: np.ndarray, v_meas: np.ndarray | None = None,
           z: np.ndarray | None = None, road: np.ndarray | None = None) -> QpData:
        """Build the QP of one cycle (Eq. 3.1-3.25, module docstring).

        Args:
            x, u_prev_n, z, road: as :meth:`predict_x0` (road None: zeros with preview).
            v_meas: (4,) measured damper velocity, m/s (None: the box at the predicted one only).

        Returns:
            QpData; its x0 is the extended [x^0, R] (nxe,) with preview.
        """
        st = self.settings
        x0 = self.predict_x0(np.asarray(x, dtype=float), u_prev_n, z, road)
        if self.n_preview:
            x0 = np.concatenate([x0, np.zeros(self.n_road_in) if road is None else road])
        v0 = x0[DEFL_RATE]
        box_lo, box_hi = self.u0_box(v0, v_meas)
        U0, p = self.passive_emulation(x0, box_lo, box_hi)
        g = self.F.T @ x0
        b_var = self.Bvx @ x0
        b_const = self.b_const
        # Where a step's passivity set is empty at U^0 (|v| beyond cap/c_min, a state far outside
        # the model's range) loosen those rows like Eq. 3.25 so U^0 stays strictly feasible;
        # only predicted inputs (k >= 1) are affected, never the sent one.
        slack = self.A_plus @ U0
        slack -= b_var
        slack.reshape(-1, self.rows_per_group)[:] *= p[:, None]
        slack -= b_const  # = p (A_plus U0 - b_var) - b_const, the rows' slack at U^0
        if slack.min() <= 1e-9:
            bad = slack <= 1e-9
            b_const = b_const.copy()
            b_const[bad] += (slack[bad] - 1e-9) / st.eta
        # Adaptive rattle space (Eq. 3.22-3.25) from the passive-emulation prediction; step 0
        # (rows 0-3) is not affected by U.
        xu = np.concatenate([x0, U0])
        y_def = self._Md_all_1 @ xu
        near = np.flatnonzero(y_def <= self._rs_thr_1)
        if not near.size:
            A_rs, b_rs, near = self._no_rs
        else:
            if near.size > st.rs_rows_max:
                near = near[np.argsort(y_def[near] + self.d_rs[near + 4])[:st.rs_rows_max]]
            near = near + 4
            A_rs = self.MdU[near]
            b_rs = -self.d_rs[near] - self.Mdx[near] @ x0
            v_rs = float(np.min(A_rs @ U0 - b_rs))
            if v_rs <= 1e-9:
                b_rs = b_rs + (min(0.0, v_rs) - 1e-9) / st.eta
        if self.liftoff_L.size:
            A_rs, b_rs, near = self.liftoff_rows(x0, U0, xu, A_rs, b_rs, near)
        return QpData(H=self.H, g=g, A_plus=self.A_plus, b_const=b_const, b_var=b_var,
                      p=p, rows_per_group=self.rows_per_group, box_lo=box_lo, box_hi=box_hi,
                      A_rs=A_rs, b_rs=b_rs, rs_index=near, U0=U0, x0=x0, v0=v0)

    def predicted_tyre_force(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """(n_tyres * steps,) normalised dynamic tyre force of the lift-off rows' tyres over
        steps 1..liftoff_steps (step-major) at x0 (nxe,), U (n_u,)."""
        return self.Mtx @ x0 + self.MtU @ U

    def liftoff_rows(self, x0: np.ndarray, U0: np.ndarray, xu: np.ndarray, A_rs: np.ndarray,
                     b_rs: np.ndarray, near: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rattle rows with the lift-off rows MtU U >= -L - Mtx x0 appended (module
        docstring): where y_t(U^0) <= -kappa L, the deepest liftoff_rows_max per tyre and at
        most as many as the rattle rows leave of rs_rows_max (the rattle rows come first: they
        keep the bump stop off), each loosened like Eq. 3.25 where U^0 does not meet it
        strictly (rs_index of a lift-off row: LIFTOFF_INDEX0 + its row); ``xu``: [x0; U0]."""
        st, L = self.settings, self.liftoff_L
        depth = -(self._Mt_all @ xu) / L
        cand = np.flatnonzero(depth >= st.kappa)
        room = st.rs_rows_max - near.size
        if not cand.size or room <= 0:
            return A_rs, b_rs, near
        cand = cand[np.argsort(-depth[cand], kind="stable")]  # deepest first
        n_ty = len(self.liftoff_tyres)
        rank = np.zeros(cand.size, dtype=np.int64)
        for j in range(n_ty):  # rank of each candidate among its tyre's (row % n_ty)
            mine = cand % n_ty == j
            rank[mine] = np.arange(int(mine.sum()))
        cand = np.sort(cand[rank < st.liftoff_rows_max][:room])
        A_t = self.MtU[cand]
        b_t = -L[cand] - self.Mtx[cand] @ x0
        slack = A_t @ U0 - b_t
        bad = slack <= 1e-9
        b_t[bad] += (slack[bad] - 1e-9) / st.eta
        return (np.vstack([A_rs, A_t]), np.concatenate([b_rs, b_t]),
                np.concatenate([near, LIFTOFF_INDEX0 + cand]))

    def predicted_velocity(self, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """(4 Nu,) damper velocities (m/s) over the input horizon at x0 (nxe,), U (n_u,)."""
        return self.Mvx @ x0 + self.MvU @ U
