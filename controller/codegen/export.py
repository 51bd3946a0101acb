"""Export the precomputed MPC (controller/mpc/formulation.py), the DBC layout and the state
estimator (controller/estimation/online.py, ``export_estimator``) as plain data.

Everything the generated C needs is read here from the Python objects (``MpcController``, its
``MpcFormulation`` and ``dbc.codec.Codec``), so a change of horizons, weights, model options or
DBC scaling changes only the emitted arrays and macros, never the C templates. The structural
assumptions the templates rely on are checked here and fail with a clear error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from controller.daemon.safety import SafetyLimits, grid_floor
from controller.estimation.model import I_X
from controller.estimation.online import OnlineEstimator
from controller.mpc.controller import MpcController
from controller.mpc.daqp_solver import DaqpSolver
from controller.mpc.ipm import InteriorPointSolver
from dbc import database as dbm
from dbc.codec import Codec
from plant.state import DEFL, DEFL_RATE, N_DAMPERS, N_STATES


@dataclass
class ExportData:
    """Named scalars (ints and floats, become #defines) and arrays (become const tables)."""

    ints: dict[str, int] = field(default_factory=dict)
    floats: dict[str, float] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    int_arrays: dict[str, np.ndarray] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)


def default_safety_limits(ctrl: MpcController, codec: Codec) -> SafetyLimits:
    """The daemon's default safety limits (controller/daemon/loop_base.py, default config).

    force_max = the largest DBC force grid point <= dampers.f_max (N), region tolerance = half
    the DBC force resolution + 1 uN, force rate 2.4e6 N/s, cycle time 0.005 s.

    Args:
        ctrl: the controller (its truck's damper parameters).
        codec: the DBC codec (the DamperCommand force scaling).
    """
    d = ctrl.params.dampers
    lay = codec.layouts[dbm.COMMAND_MESSAGE]
    step = float(lay.scales[lay.index("force_fl")])
    return SafetyLimits(force_max=grid_floor(d.f_max, step), force_rate_max=2.4e6,
                        passive_coefficient=d.failsafe_coefficient,
                        region_tolerance=0.5 * step + 1e-6, cycle_time=0.005)


def _interior_point(ctrl: MpcController) -> InteriorPointSolver:
    """The controller's interior-point solver: its own (ipm) or the DAQP path's fallback."""
    s = ctrl.solver.fallback if isinstance(ctrl.solver, DaqpSolver) else ctrl.solver
    if not isinstance(s, InteriorPointSolver):
        raise ValueError(f"codegen: only the interior-point ('mpc') and DAQP ('mpc-daqp') "
                         f"paths are generated, got solver {ctrl.solver_name!r}")
    return s


def _check_daqp(s: DaqpSolver) -> None:
    if s.shift_horizon or s.settings != {"iter_limit": s.max_iter}:
        raise ValueError("codegen: the C DAQP path keeps the working set unshifted and DAQP's "
                         f"default settings; got shift_horizon={s.shift_horizon}, settings "
                         f"{s.settings}")
    if s.rs_slots != s.formulation.settings.rs_rows_max:
        raise ValueError(f"codegen: DAQP rattle slots {s.rs_slots} != rs_rows_max "
                         f"{s.formulation.settings.rs_rows_max}")


def daqp_arena_doubles(n: int, m_rows: tuple[int, ...], ms: int = 4) -> int:
    """Doubles of the arena DAQP's set-up of one workspace per entry of ``m_rows`` needs.

    DAQP 0.11 allocates per workspace (api.c: allocate_daqp_workspace, allocate_daqp_ldp):
    L (n+1)(n+2)/2, Rinv n(n+1)/2, M n (m - ms), eight vectors of n + 1, six of m, and its
    settings; each block is rounded up to whole doubles. A quarter and 512 doubles are added
    (the test checks what the set-up really takes against this).

    Args:
        n: QP variables; m_rows: each workspace's rows m (simple bounds included); ms: bounds.
    """
    total = 0
    for m in m_rows:
        base = (n + 1) * (n + 2) // 2 + n * (n + 1) // 2 + n * (m - ms) + 8 * (n + 1) \
            + 6 * m + 64
        total += base + base // 4 + 512
    return total


def _check_structure(ctrl: MpcController) -> None:
    f = ctrl.formulation
    _interior_point(ctrl)
    if isinstance(ctrl.solver, DaqpSolver):
        _check_daqp(ctrl.solver)
    if (DEFL, DEFL_RATE) != (slice(0, 4), slice(11, 15)):
        raise ValueError("codegen: plant.state DEFL/DEFL_RATE moved; templates assume 0:4, 11:15")
    r = f.rows_per_group
    if r != 2 + len(f.inner.a):
        raise ValueError(f"codegen: passivity group of {r} rows, expected lower + "
                         f"{len(f.inner.a)} chords + cap")
    if f.A_plus.shape != (f.n_groups * r, f.n_u) or f.n_groups != 4 * (f.settings.nu - 1):
        raise ValueError(f"codegen: unexpected passivity row layout {f.A_plus.shape}")
    if f.n_internal < 0 or f.nx != N_STATES + f.n_internal:
        raise ValueError(f"codegen: nx = {f.nx} is not 22 + internal states")
    if f.liftoff_L.size:
        raise ValueError(f"codegen: lift-off rows (MpcSettings.liftoff = "
                         f"{f.settings.liftoff}) are not generated; use a preset without them")
    s = _interior_point(ctrl)
    if getattr(s, "mu_decrease", 1.0) != 1.0 or getattr(s, "tol", 0.0) != 0.0:
        raise ValueError("codegen: the C solver has a fixed mu and a fixed iteration count "
                         "(mu_decrease = 1, tol = 0)")
    if not getattr(s, "switching", True):
        raise ValueError("codegen: the C solver always switches (InteriorPointSolver.switching)")
    if ctrl.time_budget_s is not None:
        raise ValueError("codegen: a time budget is not generated (fixed iteration count); "
                         "build the controller without time_budget_s")


def export_controller(ctrl: MpcController, codec: Codec | None = None,
                      limits: SafetyLimits | None = None) -> ExportData:
    """All tables and constants of the generated library for ``ctrl`` and the DBC.

    Args:
        ctrl: an interior-point MpcController (its structure is checked: ValueError).
        codec: the DBC codec (default: Codec()).
        limits: the safety limits (default: :func:`default_safety_limits`).
    """
    _check_structure(ctrl)
    codec = codec or Codec()
    limits = limits or default_safety_limits(ctrl, codec)
    f, st = ctrl.formulation, ctrl.formulation.settings
    solver = _interior_point(ctrl)
    e = ExportData()
    nz = f.n_internal
    # preview (controller/mpc/preview.py): every x0 table has the nxe = nx + NR columns of
    # x0e = [x0, R]; R's block 0 acts over the delay through E_tau (Eq. P.1)
    e.ints.update(NR=f.n_road_in, NXE=f.nxe)
    e.ints.update(NX=f.nx, NZ=nz, NU=f.n_u, NH=st.nu, NY4=4 * st.ny, NPASS=f.A_plus.shape[0],
                  NGROUPS=f.n_groups, R=f.rows_per_group, NCHORD=len(f.inner.a),
                  RS_MAX=st.rs_rows_max, N_ITER=solver.n_max,
                  U0_EXACT=int(st.u0_region == "exact"))
    e.floats.update(
        MU=solver.mu, ETA=solver.eta, KAPPA=st.kappa, OVERLAP=st.overlap,
        MIN_BOX_WIDTH=st.min_box_width, U_MAX=f.u_max,
        CMIN_N=f._cmin_n, CAP_N=f._cap_n, INNER_CMIN=f.inner.c_min, INNER_CAP=f.inner.cap,
        REG_CMIN=f.region.c_min, REG_CMAX=f.region.c_max, REG_FMAX=f.region.f_max,
        SAFE_FORCE_MAX=limits.force_max, SAFE_RATE_MAX=limits.force_rate_max,
        SAFE_C_PASS=limits.passive_coefficient, SAFE_REGION_TOL=limits.region_tolerance,
        CYCLE_TIME=limits.cycle_time,
        U0_FMAX_N=f.region.f_max / f.u_max, U0_CMAX_F=f.region.c_max / f.region.f_max,
        U0_MARGIN_N=st.u0_margin / f.u_max)
    a = e.arrays
    a["A_tau"], a["B_tau"] = f.A_tau, f.B_tau
    if f.n_preview:
        a["E_tau"] = f.E_tau
    a["A_rest_z"], a["B_rest_z"] = f._A_rest[N_STATES:], f._B_rest[N_STATES:]
    a["H2"] = 2.0 * f.H  # the solver's 2H (ipm.py: H2 = 2.0 * qp.H)
    a["Ft"] = np.ascontiguousarray(f.F.T)
    a["Md_allT"] = np.ascontiguousarray(f.Md_all.T)  # column-major: build_rows' axpy form
    a["d_rs"] = f.d_rs
    a["Mvx"], a["MvU"] = f.Mvx, f.MvU
    a["K_x"], a["K_u"] = f._K_x, f._K_u
    a["A_plus"], a["Bvx"], a["b_const"] = f.A_plus, f.Bvx, f.b_const
    a["chord_a"], a["chord_b"] = f._chord_a, f._chord_b
    a["inner_a"], a["inner_b"] = f.inner.a, f.inner.b
    a["b_pass_n"] = np.broadcast_to(f.b_pass_n, (N_DAMPERS,)).astype(float)
    a["b_pass"] = np.broadcast_to(ctrl.b_pass, (N_DAMPERS,)).astype(float)
    e.ints["SOLVER_DAQP"] = int(isinstance(ctrl.solver, DaqpSolver))
    if isinstance(ctrl.solver, DaqpSolver):
        _export_daqp(e, ctrl.solver)
    _export_dbc(e, codec)
    e.notes.update(controller=ctrl.name, settings=repr(st))
    return e


def _export_daqp(e: ExportData, s: DaqpSolver) -> None:
    """The DAQP path's budget and switching constants, its group-velocity map and arena."""
    f = s.formulation
    n_pass = f.A_plus.shape[0]
    if f.Mgx.shape != (f.n_groups, f.nxe) or f.MgU.shape != (f.n_groups, f.n_u):
        raise ValueError(f"codegen: group velocity map {f.Mgx.shape}, {f.MgU.shape}, expected "
                         f"({f.n_groups}, {f.nxe}), ({f.n_groups}, {f.n_u})")
    need = daqp_arena_doubles(f.n_u, (4 + n_pass, 4 + n_pass + s.rs_slots))
    e.ints.update(DAQP_MAX_ITER=s.max_iter, DAQP_MAX_ITER_CYCLE=s.max_iter_cycle,
                  DAQP_MIN_RESOLVE_ITER=s.min_resolve_iter, DAQP_MAX_RESOLVES=s.max_resolves,
                  DAQP_WARM=int(s.warm), DAQP_ARENA_NEED=need, DAQP_ARENA_DOUBLES=need)
    e.arrays["Mgx"], e.arrays["MgU"] = f.Mgx, f.MgU  # formulation.group_velocity


def _export_dbc(e: ExportData, codec: Codec) -> None:
    g = codec.state
    n_sig = len(g.names)
    e.ints.update(N_STATE_FRAMES=g.n_msgs, N_STATE_SIG=n_sig)
    e.int_arrays["state_msg"] = g.msg_of.astype(np.int64)
    e.int_arrays["state_start"] = g.starts.astype(np.int64)
    e.int_arrays["state_len"] = g.lengths.astype(np.int64)
    e.int_arrays["state_signed"] = g.signed.astype(np.int64)
    e.int_arrays["state_index"] = codec.state_perm.astype(np.int64)  # into [x (22), speed]
    e.int_arrays["state_data_id"] = np.array(g.data_ids, dtype=np.int64)
    e.int_arrays["state_frame_id"] = np.array(codec.state_ids, dtype=np.int64)
    e.arrays["state_scale"], e.arrays["state_offset"] = g.scales, g.offsets
    e.arrays["state_lo"], e.arrays["state_hi"] = g.lo - g.tol, g.hi + g.tol
    lay = codec.layouts[dbm.COMMAND_MESSAGE]
    want = ("mode", "state_seq", "force_fl", "force_fr", "force_rl", "force_rr")
    if lay.signals != want:
        raise ValueError(f"codegen: DBC {lay.name} signals {lay.signals}, expected {want}")
    e.ints.update(CMD_DATA_ID=lay.data_id, CMD_FRAME_ID=lay.frame_id)
    e.int_arrays["cmd_start"] = lay.starts.astype(np.int64)
    e.int_arrays["cmd_len"] = lay.lengths.astype(np.int64)
    e.int_arrays["cmd_signed"] = lay.signed.astype(np.int64)
    e.arrays["cmd_scale"], e.arrays["cmd_offset"] = lay.scales, lay.offsets
    e.arrays["cmd_lo"], e.arrays["cmd_hi"] = lay.lo, lay.hi


def export_estimator(est: OnlineEstimator) -> ExportData:
    """The tables and dimensions of the generated estimator (templates/tsc_est.c) for ``est``.

    Read from ``est.tables()`` (controller/estimation/online.py): a retune of its matrices or
    settings changes only these, never the C. Arrays are named ``est_*`` (C symbols
    ``tsc_est_*``), dimensions become ``TSC_EST_*``; ValueError where the shapes do not fit.
    """
    t = est.tables()
    Ad, Bd, C = t["Ad"], t["Bd"], t["C"]
    nz, ny, nu = Ad.shape[0], C.shape[0], Bd.shape[1]
    nread = t["rest"].shape[0]
    ch = np.asarray(t["channels"], dtype=np.int64)
    want = {"Ad": (nz, nz), "Bd": (nz, nu), "C": (ny, nz), "K": (nz, ny), "offset": (ny,),
            "channels": (ny,), "innovation_std": (ny,)}
    if (I_X.start, I_X.stop, I_X.step) not in ((0, N_STATES, None), (0, N_STATES, 1)):
        raise ValueError("codegen: the estimate is no longer z[0:22] (estimation.model.I_X)")
    if nz < N_STATES or nu != N_DAMPERS or np.any((ch < 0) | (ch >= nread)):
        raise ValueError(f"codegen: estimator of {nz} states, {nu} inputs, channels {ch} of "
                         f"{nread} readings")
    fe = "M0" in t
    nf, nout = (t["Af"].shape[0], t["Cf"].shape[0]) if fe else (0, 0)
    if fe:
        want.update(M0=(nf, nread), Af=(nf, nf), Bf=(nf, nread), Cf=(nout, nf),
                    Df=(nout, nread), replaced=(nout,))
        rep = np.asarray(t["replaced"], dtype=np.int64)
        if np.any((rep < 0) | (rep >= N_STATES)):
            raise ValueError(f"codegen: front end replaces entries {rep} outside the 22 states")
    for k, shape in want.items():
        if np.shape(t[k]) != shape:
            raise ValueError(f"codegen: estimator table {k} has shape {np.shape(t[k])}, "
                             f"expected {shape}")
    e = ExportData()
    e.ints.update(NREAD=nread, NZ=nz, NY=ny, NU=nu, NX=N_STATES, NF=nf, NOUT=nout,
                  NF_ALLOC=max(nf, 1), NOUT_ALLOC=max(nout, 1))
    a = e.arrays
    for k in ("offset", "Ad", "Bd", "C", "K", "rest", "innovation_std"):
        a[f"est_{k}"] = np.ascontiguousarray(t[k], dtype=float)
    e.int_arrays["est_channels"] = ch
    if fe:
        for k in ("M0", "Af", "Bf", "Cf", "Df"):
            a[f"est_{k}"] = np.ascontiguousarray(t[k], dtype=float)
        e.int_arrays["est_replaced"] = np.asarray(t["replaced"], dtype=np.int64)
    e.notes.update(controller="estimator", settings=f"Kalman filter {nz} states, {ny} channels"
                   + (f", kinematic front end {nf} states ({est.front_end.settings!r})"
                      if est.front_end is not None else ", no front end"))
    return e
