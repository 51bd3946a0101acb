"""OSQP (1.x) on the same condensed QP, set up once and updated every cycle.

The switching pattern p is fixed from the initial point (passive emulation), so the QP is
convex; optionally it is re-solved once after re-reading p from the solution's predicted damper
velocities (``resolve_switch``). The side p of a passivity row is moved into its bounds so the
constraint matrix never changes for the passivity rows:
p = +1: A_plus U >= b_const + b_var;  p = -1: A_plus U <= b_var - b_const.
The rattle-space rows live in ``rs_slots`` preallocated dense rows whose values are updated
(Ax) only when the selected set of rows changes; unused slots get infinite bounds. Because most
cycles have no rattle-space row at all, two OSQP problems are set up once: one without the slots
(used when the cycle has no rattle-space row: its KKT system is ~30 % smaller and each ADMM
iteration ~25 % cheaper) and one with them; every update only changes vectors (q, l, u) or the
values of the fixed slot entries (Ax), so OSQP never re-runs its setup or its symbolic
factorisation (a numeric refactorisation only when adaptive rho changes rho).
Unlike the interior-point path the iterates are not feasible: the sent input u_0 is clipped into
its (realisable) box afterwards.

Iteration budget (the anytime fallback). ADMM needs a median of ~35 iterations here, but ~5 %
of the QPs (well conditioned, cond(H) ~ 17, but with 15-26 of the ~100 rows active at the
optimum) need 200-900 from a cold start, and the re-solve after the pattern update doubles that.
The solves of one cycle therefore share one budget ``max_iter_cycle`` (default: max_iter, 120
iterations, about 0.4 ms of thread CPU here); the re-solve gets what the first solve left, and
is skipped when fewer than ``min_resolve_iter`` remain (the first solve's answer and pattern
are kept). A solve that stops on the budget (or on ``time_budget_s``, OSQP's time_limit)
answers with its last ADMM iterate, u_0 clipped into its realisable box, status "budget"
(docs/control.md: its cost in accuracy and on the road).
"""

from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from controller.mpc.formulation import MpcFormulation, QpData
from controller.mpc.ipm import SolveResult

_INF = np.inf
_OK = {osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE}
_BUDGET = {osqp.SolverStatus.OSQP_MAX_ITER_REACHED, osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED}
_OSQP_INFTY = 1e30  # OSQP's infinity (osqp.constant("OSQP_INFTY")); the wrapper clamps to it
_NO_TIME_LIMIT = 1e10  # s, OSQP's default time_limit (none)
_OK_VALS = frozenset(int(s.value) for s in _OK)
_BUDGET_VALS = frozenset(int(s.value) for s in _BUDGET)


class _Problem:
    """One OSQP problem over the passivity rows, the u_0 box and ``slots`` rattle-space rows."""

    def __init__(self, f: MpcFormulation, slots: int, opts: dict) -> None:
        n = f.n_u
        self.n_pass = f.A_plus.shape[0]
        self.slots = slots
        dense = np.vstack([f.A_plus, np.eye(n)[:4], np.ones((slots, n))])
        self.A = sp.csc_matrix(dense)
        # position in A.data of every (slot row, column) entry, for Ax updates
        rows0 = self.n_pass + 4
        self.slot_idx = np.zeros((slots, n), dtype=np.int64)
        for col in range(n):
            start, stop = self.A.indptr[col], self.A.indptr[col + 1]
            for pos, row in zip(range(start, stop), self.A.indices[start:stop], strict=True):
                if row >= rows0:
                    self.slot_idx[row - rows0, col] = pos
        self.slot_content = np.full(slots, -1, dtype=np.int64)
        self.m = dense.shape[0]
        P = sp.triu(sp.csc_matrix(2.0 * f.H), format="csc")
        self.prob = osqp.OSQP()
        self.prob.setup(P, np.zeros(n), self.A, np.full(self.m, -_INF), np.full(self.m, _INF),
                        **opts)
        self.max_iter = int(opts["max_iter"])  # the settings currently in OSQP
        self.timed = False
        # The osqp 1.x Python wrapper costs ~20 us per update + solve (it clamps the bounds
        # with constant lookups and copies ~20 info fields into a namespace on every solve);
        # call its extension object directly when it has the 1.x interface, else the wrapper.
        ext = getattr(self.prob, "_solver", None)
        self._ext = ext if all(hasattr(ext, a) for a in (
            "update_data_vec", "warm_start", "solve", "info", "solution", "update_settings")
        ) and hasattr(self.prob, "settings") else None
        self._l = np.empty(self.m)
        self._u = np.empty(self.m)
        self.zero_y = np.zeros(self.m)  # duals for a warm start after another problem's cycle

    def update_vectors(self, q: np.ndarray | None, lo: np.ndarray, hi: np.ndarray) -> None:
        """OSQP update of ``q`` (if given), l = ``lo`` and u = ``hi`` (inf as +-OSQP_INFTY).

        Args:
            q: (n_u,) linear term 2 g, or None to keep the last one.
            lo: (m,) lower bounds of the rows.
            hi: (m,) upper bounds of the rows.
        """
        if self._ext is None:
            if q is None:
                self.prob.update(l=lo, u=hi)
            else:
                self.prob.update(q=q, l=lo, u=hi)
            return
        np.maximum(lo, -_OSQP_INFTY, out=self._l)
        np.minimum(hi, _OSQP_INFTY, out=self._u)
        self._ext.update_data_vec(q=q, l=self._l, u=self._u)

    def warm(self, x: np.ndarray, y: np.ndarray | None = None) -> None:
        """Warm-start OSQP from primal ``x`` (n_u,) and, if given, duals ``y`` (m,)."""
        (self._ext or self.prob).warm_start(x, y)

    def run(self) -> tuple[np.ndarray, int, int]:
        """Solve: (x (n_u,) a fresh array, iterations, OSQP status value)."""
        if self._ext is None:
            res = self.prob.solve(raise_error=False)
            return np.asarray(res.x, dtype=float), int(res.info.iter), int(res.info.status_val)
        ext = self._ext
        ext.solve()
        info = ext.info
        return ext.solution.x, int(info.iter), int(info.status_val)

    def update_slots(self, qp: QpData) -> None:
        """Write the rattle rows of ``qp`` into the slots whose row changed (Ax update)."""
        n_rs = qp.A_rs.shape[0]
        if not n_rs:
            return  # unused slots keep their values (their bounds are infinite)
        want = np.full(self.slots, -1, dtype=np.int64)
        want[:n_rs] = qp.rs_index
        changed = np.flatnonzero((want != self.slot_content) & (want >= 0))
        if changed.size:
            vals = qp.A_rs[changed]
            self.prob.update(Ax=vals.ravel(), Ax_idx=self.slot_idx[changed].ravel())
            self.slot_content[changed] = want[changed]

    def limit(self, max_iter: int, time_limit: float | None) -> None:
        """Set ``max_iter`` and ``time_limit`` (s; None: none) only when they change.

        Only on a change: the wrapper's update_settings costs ~7 us, the extension's ~0.4 us.
        """
        if time_limit is None and not self.timed and max_iter == self.max_iter:
            return
        tl = _NO_TIME_LIMIT if time_limit is None else time_limit
        if self._ext is None:
            self.prob.update_settings(max_iter=max_iter, time_limit=tl)
        else:
            st = self.prob.settings
            st.max_iter, st.time_limit = max_iter, tl
            self._ext.update_settings(st)
        self.max_iter, self.timed = max_iter, time_limit is not None


class OsqpSolver:
    """OSQP path behind the same ``solve(qp, time_budget_s)`` interface as the IPM.

    eps: OSQP eps_abs = eps_rel (default 2e-3: on the split problem, whose relative termination
    test counts no placeholder rattle rows, this takes a median 35 iterations for the u_0
    accuracy of 1e-3 on a problem padded with the 16 rows); max_iter: iterations of one solve
    (default 120); max_iter_cycle: iterations of all solves of one cycle together (default
    None: the same max_iter, shared by the first solve and the re-solve); min_resolve_iter:
    fewest iterations worth a re-solve; split_rattle: a second OSQP problem without the
    rattle-space slots for the cycles without rattle rows (False: one problem for all
    cycles)."""

    name = "osqp"

    def __init__(self, formulation: MpcFormulation, *, eps: float = 2e-3, max_iter: int = 120,
                 max_iter_cycle: int | None = None, min_resolve_iter: int = 10,
                 rs_slots: int | None = None, resolve_switch: bool = True,
                 adaptive_rho_interval: int = 25, warm_start: bool = True,
                 split_rattle: bool = True, **settings) -> None:
        f = formulation
        self.n_u = f.n_u
        self.n_pass = f.A_plus.shape[0]
        self.rs_slots = rs_slots if rs_slots is not None else f.settings.rs_rows_max
        self.resolve_switch = resolve_switch
        self.warm = warm_start
        self.formulation = f
        if max_iter < 1 or (max_iter_cycle is not None and max_iter_cycle < 1):
            raise ValueError(f"OsqpSolver: max_iter and max_iter_cycle must be >= 1, got "
                             f"{max_iter}, {max_iter_cycle}")
        self.max_iter = max_iter
        self.max_iter_cycle = max_iter if max_iter_cycle is None else max_iter_cycle
        self.min_resolve_iter = min_resolve_iter
        opts = dict(verbose=False, eps_abs=eps, eps_rel=eps, max_iter=max_iter,
                    polishing=False, warm_starting=True, eps_prim_inf=1e-9, eps_dual_inf=1e-9,
                    adaptive_rho_interval=adaptive_rho_interval, check_termination=5)
        opts.update(settings)
        self._slotted = _Problem(f, self.rs_slots, opts)
        # cycles without rattle-space rows (split_rattle False: the slotted problem for all)
        self._plain = _Problem(f, 0, opts) if split_rattle and self.rs_slots else self._slotted
        self.m = self._slotted.m
        self._last: _Problem | None = None  # the problem solved in the previous cycle
        self._prev: np.ndarray | None = None
        self._lo = np.full(self.m, -_INF)
        self._hi = np.full(self.m, _INF)

    @property
    def prob(self) -> osqp.OSQP:
        """The OSQP problem with the rattle-space slots (the one used with rattle rows)."""
        return self._slotted.prob

    def reset(self) -> None:
        """Drop the warm start (the last answer and which problem solved it)."""
        self._prev = None
        self._last = None

    def _bounds(self, qp: QpData, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) of every row of the slotted problem for side pattern p, written into two
        preallocated arrays (OSQP copies them on update; the plain problem uses their first
        n_pass + 4 rows): passivity rows one-sided by p, the u_0 box, rattle slots."""
        n_rs = qp.A_rs.shape[0]
        if n_rs > self.rs_slots:
            raise ValueError(f"OsqpSolver: {n_rs} rattle-space rows but only {self.rs_slots} "
                             "slots (MpcSettings.rs_rows_max)")
        n_pass = self.n_pass
        pos = np.repeat(p > 0, qp.rows_per_group)
        lo, hi = self._lo, self._hi
        lo_p, hi_p = lo[:n_pass], hi[:n_pass]
        np.add(qp.b_const, qp.b_var, out=lo_p)
        lo_p[~pos] = -_INF
        np.subtract(qp.b_var, qp.b_const, out=hi_p)
        hi_p[pos] = _INF
        lo[n_pass:n_pass + 4] = qp.box_lo
        hi[n_pass:n_pass + 4] = qp.box_hi
        lo[n_pass + 4:n_pass + 4 + n_rs] = qp.b_rs
        lo[n_pass + 4 + n_rs:] = -_INF  # unused slots; their upper bounds stay infinite
        return lo, hi

    def solve(self, qp: QpData, time_budget_s: float | None = None) -> SolveResult:
        """The cycle's answer: OSQP at U0's pattern, once more where the re-read p differs.

        Args:
            qp: the cycle's QP (MpcFormulation.qp).
            time_budget_s: wall time, s, of all solves (OSQP's time_limit; None: no limit).

        Returns:
            U (n_u,) with u_0 clipped into its box, its pattern p (n_groups,) and status 'ok',
            'budget' (the last ADMM iterate) or 'failed' (U0).
        """
        t0 = time.perf_counter()
        pr = self._plain if qp.A_rs.shape[0] == 0 else self._slotted
        pr.update_slots(qp)
        m = pr.m
        p = qp.p.copy()
        lo, hi = self._bounds(qp, p)
        pr.update_vectors(2.0 * qp.g, lo[:m], hi[:m])
        if self.warm:
            x_ws = qp.U0 if self._prev is None else np.concatenate([self._prev[4:],
                                                                    self._prev[-4:]])
            if pr is self._last:
                pr.warm(x_ws)
            else:  # its duals are from another cycle's rows: start them at zero
                pr.warm(x_ws, pr.zero_y)
        self._last = pr
        budget = self.max_iter_cycle
        iters, status = 0, "failed"
        U = qp.U0.copy()
        p_first = p
        for attempt in range(2 if self.resolve_switch else 1):
            n_it = min(self.max_iter, budget - iters)
            if attempt and n_it < self.min_resolve_iter:
                p = p_first  # no budget left for the re-solve: keep the first answer
                break
            left = None
            if time_budget_s is not None:
                left = time_budget_s - (time.perf_counter() - t0)
                if left <= 0:
                    status = "budget" if attempt else "failed"
                    if attempt:
                        p = p_first
                    break
            pr.limit(n_it, left)
            x, n_done, sv = pr.run()
            iters += n_done
            if (sv in _OK_VALS or sv in _BUDGET_VALS) and np.isfinite(x).all():
                U = x
                status = "ok" if sv in _OK_VALS else "budget"
            else:
                if attempt == 0:
                    status = "failed"
                else:  # keep the first solve's answer and its pattern
                    p = p_first
                break
            if attempt == 0 and self.resolve_switch:
                v = self.formulation.group_velocity(qp.x0, U)
                p_new = np.where(v >= 0, 1.0, -1.0)
                if np.array_equal(p_new, p):
                    break
                p_first, p = p, p_new
                lo, hi = self._bounds(qp, p)
                pr.update_vectors(None, lo[:m], hi[:m])
                pr.warm(U)
        if status != "failed":
            U = np.array(U, dtype=float)
            U[:4] = np.minimum(np.maximum(U[:4], qp.box_lo), qp.box_hi)  # u_0 stays realisable
            self._prev = U
        return SolveResult(U, iters, status, time.perf_counter() - t0,
                           objective=qp.objective(U), p=p)
