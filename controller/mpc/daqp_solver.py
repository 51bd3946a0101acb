"""DAQP (dual active-set, plain C) on the same condensed QP: the exact, warm-started path.

The QP of one cycle is convex once the side pattern p of the passivity groups is fixed. As in
the OSQP path (controller/mpc/osqp_solver.py) the side of a passivity row is moved into its
bounds, so the constraint matrix of the passivity rows never changes:
p = +1: A_plus U >= b_const + b_var;  p = -1: A_plus U <= b_var - b_const.
DAQP takes the u_0 box as simple bounds (its first 4 rows), then the passivity rows, then
``rs_slots`` rattle-space rows (A_rs U >= b_rs; unused slots get infinite bounds). Two DAQP
workspaces are set up once: one without the slots (the cycles without rattle-space rows) and
one with them; a cycle only updates f and the bounds (and the slot rows of A when the selected
rattle rows change), so no memory is allocated while solving.

Solution and pattern. DAQP solves the fixed-pattern QP to its optimum (primal feasibility
1e-6). Its active set is kept by meaning: the u_0 bounds, the passivity rows of each group and
the rattle rows by their flat output index. Then p is re-read from the solution's predicted
damper velocities (``formulation.group_velocity(x0, U)``, the velocity each group's side
follows; ``predicted_velocity(x0, U)``'s last n_groups entries where the formulation has no
such method) and, where it changed, the QP is solved again warm-started from the rows of the
groups that kept their side, up to ``max_resolves`` times or until p repeats. Every answer is a
feasible point of the switched (non-convex) problem, so the answer sent is the one with the
lowest objective of the patterns solved: never worse than the first solve (whose pattern is the
OSQP path's) nor than the re-solve the OSQP path makes.

Warm start across cycles: the accepted answer's working set, as it was (a constraint of
group g, of a u_0 bound or of rattle row i active again where its group kept its side). Shifting
it with the horizon (group g + 4 of the last cycle is group g now, ``shift_horizon``) starts
DAQP further from the optimum: on 2000 closed-loop QPs (random road, fixed pattern) DAQP
needs 45743 iterations cold, 28464 warm-started from the shifted set and 13677 from the
unshifted one (p50 22 / 13 / 6 per QP; with the re-solves 56502 / 39409 / 25198): the active
rows stay at the same place in the 35 ms input horizon from one 5 ms cycle to the next. A
warm start that DAQP rejects is retried cold.

Keeping the deadline. DAQP's own time limit is not active in the wheel's build, so the budget
is an iteration cap: the solves of one cycle share ``max_iter_cycle`` DAQP iterations (each
costs about 1 us at n = 28, m ~ 100-120 here), a re-solve is skipped when fewer than
``min_resolve_iter`` are left, and ``time_budget_s`` (wall time, s) is checked before each solve.
When the first solve does not end optimal and feasible (iteration cap, a numerical failure, or
no time left), the cycle is answered by the interior-point solver (ipm.py) from the passive
emulation with the time that is left: it is anytime, every iterate strictly feasible, so it
answers a passive input whenever it stops (with no time left: the passive emulation itself);
status "budget" when the cap or the time stopped DAQP, the IP's status otherwise. The sent u_0
is clipped into its realisable box in every case.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import daqp
import numpy as np

from controller.mpc.formulation import MpcFormulation, QpData
from controller.mpc.ipm import InteriorPointSolver, SolveResult

_INF = 1e30  # DAQP's infinity (DAQP_INF)
_OPTIMAL = (1, 2)  # EXIT_OPTIMAL, EXIT_SOFT_OPTIMAL
_ITERLIMIT = -4  # EXIT_ITERLIMIT
_ACTIVE_UPPER, _ACTIVE_LOWER = 1, 3  # DAQP sense bits: ACTIVE (1) | LOWER (2)
_FEAS_TOL = 1e-5  # accepted primal violation of an answer (DAQP's primal_tol is 1e-6)
# A re-solved pattern replaces the answer only if its objective is lower by more than this
# (relative): two patterns whose switched rows are inactive give the same U, and rounding alone
# must not decide which one is reported (the generated C makes the same choice).
_TIE_TOL = 1e-9


@dataclass
class WorkingSet:
    """The active constraints of an answer by meaning (the DAQP rows differ between the two
    workspaces and shift with the horizon)."""

    codes: np.ndarray  # (4 + n_pass,) DAQP sense of the u_0 bounds and passivity rows: 3 lower
    # bound active, 1 upper, 0 inactive (a row of group g is a lower bound iff p_g = +1, so
    # its code is 2 + p_g where active)
    rs: np.ndarray  # flat output indices (k*4 + l) of the active rattle-space rows
    U: np.ndarray  # the answer


class _Workspace:
    """One daqp.Model over the u_0 box (simple bounds), the passivity rows and ``slots``
    rattle-space rows, with its bound, sense and residual arrays."""

    def __init__(self, qp: QpData, slots: int, settings: dict) -> None:
        n, self.n_pass, self.slots = qp.n_u, qp.A_plus.shape[0], slots
        self.m = m = 4 + self.n_pass + slots
        self.A = np.vstack([qp.A_plus, np.zeros((slots, n))])
        self.A_plus, self.H = qp.A_plus, qp.H
        self.slot_content = np.full(slots, -1, dtype=np.int64)
        self.bu, self.bl = np.full(m, _INF), np.full(m, -_INF)
        self.sense = np.zeros(m, dtype=np.intc)
        self.res, self.tmp = np.empty(m), np.empty(m)
        self.model = daqp.Model()
        code, _ = self.model.setup(2.0 * qp.H, np.zeros(n), self.A, self.bu, self.bl,
                                   self.sense.copy())
        if code < 0:
            raise ValueError(f"DaqpSolver: DAQP setup failed (exit flag {code})")
        self.settings = dict(self.model.settings, **settings)
        self.model.settings = self.settings
        self.iter_limit = int(self.settings["iter_limit"])

    def fits(self, qp: QpData) -> bool:
        """Whether this workspace was set up for ``qp``'s A_plus and H."""
        return qp.A_plus is self.A_plus and qp.H is self.H

    def load_rattle(self, qp: QpData) -> bool:
        """Write the rattle rows of ``qp`` into the slots (only the slots whose row changed).

        Returns:
            True if A changed (ValueError if the rows exceed the slots).
        """
        n_rs = qp.A_rs.shape[0]
        if n_rs > self.slots:
            raise ValueError(f"DaqpSolver: {n_rs} rattle-space rows but only {self.slots} "
                             "slots (MpcSettings.rs_rows_max)")
        want = np.full(self.slots, -1, dtype=np.int64)
        want[:n_rs] = qp.rs_index
        changed = np.flatnonzero((want != self.slot_content) & (want >= 0))
        if not changed.size:
            return False
        self.A[self.n_pass + changed] = qp.A_rs[changed]
        self.slot_content[changed] = want[changed]
        return True

    def bounds(self, qp: QpData, prep: np.ndarray) -> None:
        """Bounds of every row of ``qp`` into bl, bu (infinite on the side p moves away from).

        Args:
            prep: (n_pass,) +-1, the side of each passivity row, repeat(p, r).
        """
        n_pass, n_rs = self.n_pass, qp.A_rs.shape[0]
        neg = prep < 0
        bl, bu = self.bl[4:4 + n_pass], self.bu[4:4 + n_pass]
        np.add(qp.b_const, qp.b_var, out=bl)
        bl[neg] = -_INF
        np.subtract(qp.b_var, qp.b_const, out=bu)
        bu[~neg] = _INF
        self.bl[:4], self.bu[:4] = qp.box_lo, qp.box_hi
        if self.slots:
            self.bl[4 + n_pass:4 + n_pass + n_rs] = qp.b_rs
            self.bl[4 + n_pass + n_rs:] = -_INF

    def set_sense(self, start: WorkingSet | None, prep: np.ndarray, qp: QpData) -> bool:
        """Mark ``start``'s constraints active for this cycle's row sides.

        A passivity row only where its group kept its side; cold (all zero) without a start.

        Args:
            start: the working set to start from, or None (cold).
            prep: (n_pass,) +-1, the side of each passivity row, repeat(p, r).
            qp: the cycle's QP (its rattle rows by rs_index).

        Returns:
            True if any constraint is marked.
        """
        sense = self.sense
        sense.fill(0)
        if start is None:
            return False
        n = 4 + self.n_pass
        sense[:n] = start.codes
        sense[4:n] *= start.codes[4:] == prep + 2.0
        if start.rs.size and qp.rs_index.size:
            sense[n:n + qp.rs_index.size][np.isin(qp.rs_index, start.rs)] = _ACTIVE_LOWER
        return bool(sense.any())

    def run(self, f: np.ndarray | None, a_changed: bool, iter_limit: int
            ) -> tuple[np.ndarray, int, int, float, np.ndarray]:
        """Update DAQP (``f`` when given, A when ``a_changed``, the bounds, sense) and solve.

        Args:
            f: (n_u,) linear term 2 g, or None to keep the last one.
            iter_limit: DAQP iterations allowed to this solve.

        Returns:
            (x (n_u,), iterations, exit flag, objective, duals (m,)).
        """
        if iter_limit != self.iter_limit:
            self.settings["iter_limit"] = self.iter_limit = iter_limit
            self.model.settings = self.settings
        code = self.model.update(f=f, A=self.A if a_changed else None, bupper=self.bu,
                                 blower=self.bl, sense=self.sense)
        if code is not None and code < 0:
            return np.zeros(0), 0, int(code), _INF, np.zeros(0)
        x, fval, flag, info = self.model.solve()
        return x, int(info["iterations"]), int(flag), float(fval), info["lam"]

    def violation(self, x: np.ndarray) -> float:
        """Largest bound violation of ``x`` (n_u,) over every row (<= 0 if feasible)."""
        res, tmp = self.res, self.tmp
        res[:4] = x[:4]
        np.dot(self.A, x, out=res[4:])
        np.subtract(self.bl, res, out=tmp)
        np.subtract(res, self.bu, out=res)
        return max(float(tmp.max()), float(res.max()))

    def working_set(self, qp: QpData, x: np.ndarray, lam: np.ndarray) -> WorkingSet:
        """The active set of DAQP's answer ``x`` for ``qp`` by meaning.

        Args:
            lam: (m,) DAQP's duals: nonzero where active, < 0 at a lower bound (code 3), > 0 at
                an upper one (code 1).
        """
        n, n_rs = 4 + self.n_pass, qp.A_rs.shape[0]
        s = np.sign(lam[:n])
        codes = (s * s * (2.0 - s)).astype(np.intc)
        rs = qp.rs_index[np.flatnonzero(lam[n:n + n_rs])] if n_rs else _NO_ROWS
        return WorkingSet(codes=codes, rs=rs, U=x)


_NO_ROWS = np.zeros(0, dtype=np.int64)


class DaqpSolver:
    """DAQP path behind the same ``solve(qp, time_budget_s)`` interface as the IPM.

    max_iter: DAQP iterations of one solve (default 150); max_iter_cycle: of all solves of one
    cycle together (default 300); min_resolve_iter: fewest iterations worth a re-solve;
    max_resolves: re-solves after re-reading p (default 3; 0: the fixed pattern only);
    warm_start: start from the last cycle's working set (else cold every cycle);
    shift_horizon: shift that working set one step (default False: it starts DAQP further
    from the optimum, module docstring);
    rs_slots: rattle-space rows of the second workspace (default MpcSettings.rs_rows_max);
    further keywords are DAQP settings. One instance per controller (it keeps the working set
    between calls)."""

    name = "daqp"

    def __init__(self, formulation: MpcFormulation, *, max_iter: int = 150,
                 max_iter_cycle: int = 300, min_resolve_iter: int = 20, max_resolves: int = 3,
                 warm_start: bool = True, shift_horizon: bool = False,
                 rs_slots: int | None = None, **settings) -> None:
        if max_iter < 1 or max_iter_cycle < 1 or max_resolves < 0:
            raise ValueError(f"DaqpSolver: need max_iter, max_iter_cycle >= 1 and "
                             f"max_resolves >= 0, got {max_iter}, {max_iter_cycle}, "
                             f"{max_resolves}")
        f = self.formulation = formulation
        self.max_iter, self.max_iter_cycle = max_iter, max_iter_cycle
        self.min_resolve_iter, self.max_resolves = min_resolve_iter, max_resolves
        self.warm, self.shift_horizon = warm_start, shift_horizon
        self.rs_slots = f.settings.rs_rows_max if rs_slots is None else rs_slots
        self.settings = dict(settings, iter_limit=max_iter)
        st = f.settings
        self.fallback = InteriorPointSolver(mu=st.mu, eta=st.eta, n_max=st.n_max)
        self._gv = getattr(f, "group_velocity", None)
        self._ws: dict[bool, _Workspace] = {}  # by "has rattle-space slots"
        self._last: WorkingSet | None = None
        self.fallbacks = 0  # cycles answered by the interior-point fallback

    def reset(self) -> None:
        """Drop the warm start (the last cycle's working set)."""
        self._last = None

    def group_velocity(self, qp: QpData, U: np.ndarray) -> np.ndarray:
        """(n_groups,) damper velocity (m/s) each passivity group's side follows at ``U``.

        Args:
            qp: the cycle's QP (its x0).
            U: (n_u,) normalised input sequence.
        """
        if self._gv is not None:
            return self._gv(qp.x0, U)
        v = self.formulation.predicted_velocity(qp.x0, U)
        return v[v.size - qp.p.size:]

    def _workspace(self, qp: QpData) -> _Workspace:
        slotted = qp.A_rs.shape[0] > 0
        ws = self._ws.get(slotted)
        if ws is None or not ws.fits(qp):
            ws = self._ws[slotted] = _Workspace(qp, self.rs_slots if slotted else 0,
                                                self.settings)
        return ws

    def solve(self, qp: QpData, time_budget_s: float | None = None) -> SolveResult:
        """The cycle's answer: DAQP over re-read side patterns, else the IP fallback.

        Args:
            qp: the cycle's QP (MpcFormulation.qp).
            time_budget_s: wall time, s, checked before each solve; the IP fallback gets what
                is left (None: no limit).

        Returns:
            The lowest-objective answer of the patterns solved (or the IP fallback's), with its
            p (n_groups,), u_0 clipped into its box.
        """
        t0 = time.perf_counter()
        deadline = None if time_budget_s is None else t0 + time_budget_s
        ws = self._workspace(qp)
        a_changed = bool(ws.slots) and ws.load_rattle(qp)
        r = qp.rows_per_group
        p = qp.p
        prep = np.repeat(p, r)
        warm = ws.set_sense(self._start(qp) if self.warm else None, prep, qp)
        f: np.ndarray | None = 2.0 * qp.g
        iters, solves, cause = 0, 0, "failed"
        best = None
        tried = [p]
        while solves <= self.max_resolves:
            left = self.max_iter_cycle - iters
            if left < (self.min_resolve_iter if solves else 1) or (
                    deadline is not None and time.perf_counter() >= deadline):
                cause = "budget"
                break
            ws.bounds(qp, prep)
            x, n_it, flag, fval, lam = ws.run(f, a_changed, min(self.max_iter, left))
            f, a_changed = None, False
            iters += n_it
            if flag not in _OPTIMAL and warm and best is None:
                warm = ws.set_sense(None, prep, qp)  # a rejected warm start: retry cold
                continue
            solves += 1
            if flag not in _OPTIMAL or ws.violation(x) > _FEAS_TOL:
                cause = "budget" if flag == _ITERLIMIT else "failed"
                break
            found = ws.working_set(qp, x, lam)
            if best is None or fval < best[0] - _TIE_TOL * max(1.0, abs(best[0])):
                best = (fval, p, found)
            p_new = np.where(self.group_velocity(qp, x) >= 0, 1.0, -1.0)
            if any(np.array_equal(p_new, q) for q in tried):
                break
            tried.append(p_new)
            p, prep = p_new, np.repeat(p_new, r)
            warm = ws.set_sense(found, prep, qp)
        if best is None:
            return self._fallback(qp, deadline, iters, cause, t0)
        _, p, found = best
        U = found.U.copy()
        U[:4] = np.minimum(np.maximum(U[:4], qp.box_lo), qp.box_hi)  # u_0 stays realisable
        found.U = U
        self._last = found
        return SolveResult(U, iters, "ok", time.perf_counter() - t0,
                           switches=int(np.count_nonzero(p != qp.p)),
                           objective=qp.objective(U), p=p.copy())

    def _start(self, qp: QpData) -> WorkingSet | None:
        """Where the last cycle's answer leaves this cycle's DAQP: its working set as it was
        (the default: the rows at the same place in the horizon), or one step on
        (``shift_horizon``: group g + 4 -> g, rattle row i + 4 -> i, the last step's groups
        inactive, a u_0 bound active where the last u_1 lies on or beyond it)."""
        last = self._last
        if last is None or not self.shift_horizon:
            return last
        shift = 4 * qp.rows_per_group
        codes = np.zeros_like(last.codes)
        codes[4:codes.size - shift] = last.codes[4 + shift:]
        u1 = last.U[4:8]
        codes[:4] = (u1 <= qp.box_lo) * _ACTIVE_LOWER + (u1 >= qp.box_hi) * _ACTIVE_UPPER
        return WorkingSet(codes=codes, rs=last.rs - 4, U=last.U)

    def _fallback(self, qp: QpData, deadline: float | None, iters: int, cause: str,
                  t0: float) -> SolveResult:
        """The interior-point answer from the passive emulation with the time left (anytime:
        the passive emulation itself when none is left); the warm start is dropped."""
        self.fallbacks += 1
        self._last = None
        left = None if deadline is None else max(deadline - time.perf_counter(), 0.0)
        res = self.fallback.solve(qp, left)
        U = res.U.copy()
        U[:4] = np.minimum(np.maximum(U[:4], qp.box_lo), qp.box_hi)
        status = "budget" if cause == "budget" and res.status != "failed" else res.status
        return SolveResult(U, iters + res.iterations, status, time.perf_counter() - t0,
                           switches=res.switches, objective=qp.objective(U), p=res.p)
