/* DAQP path of the generated MPC (tsc_daqp.c; controller/mpc/daqp_solver.py in C).
 *
 * The condensed QP of tsc.c solved exactly by DAQP (dual active set, MIT licence, the C library
 * of the Python path's daqp release, compiled into this library from daqp/), warm-started from
 * the last cycle's working set, its side pattern re-read and re-solved, with the interior point
 * as the fallback. DAQP's own set-up allocates; here every allocation comes from the arena in
 * tsc_daqp_ctx and happens in tsc_init, none while solving (tsc_daqp_refused() counts any
 * request outside a set-up: it must stay 0).
 */
#ifndef TSC_DAQP_H
#define TSC_DAQP_H

#include <stdint.h>
#include "types.h" /* DAQP: DAQPWorkspace, DAQPProblem (daqp/include) */

#define TSC_DAQP_M_MAX (4 + TSC_NPASS + TSC_RS_MAX)

typedef struct {
    double pool[TSC_DAQP_ARENA_DOUBLES]; /* DAQP's workspace memory */
    uint32_t used;                       /* doubles handed out */
    uint32_t overflow;                   /* requests that did not fit (set-up then fails) */
} tsc_arena;

typedef struct {                      /* one DAQP workspace (with or without rattle slots) */
    DAQPWorkspace work;
    DAQPProblem qp;
    double A[(TSC_NPASS + TSC_RS_MAX) * TSC_NU]; /* A_plus, then the slots' rattle rows */
    double f[TSC_NU];
    double bu[TSC_DAQP_M_MAX];
    double bl[TSC_DAQP_M_MAX];
    double x[TSC_NU];
    double lam[TSC_DAQP_M_MAX];
    int sense[TSC_DAQP_M_MAX];
    int32_t slot_content[TSC_RS_MAX + 1]; /* flat output index in each slot, -1: none */
    int32_t slots, m, iter_limit, ready;
} tsc_daqp_ws;

typedef struct {                      /* an answer's working set by meaning (WorkingSet) */
    int32_t codes[4 + TSC_NPASS];     /* 3 lower bound active, 1 upper, 0 inactive */
    int32_t rs[TSC_RS_MAX + 1];       /* flat output indices of the active rattle rows */
    int32_t n_rs;
    int32_t valid;
    double U[TSC_NU];
} tsc_daqp_set;

typedef struct {
    tsc_arena arena;
    double H2[TSC_NU * TSC_NU];       /* DAQP's H (2H); a copy: DAQP takes a mutable pointer */
    tsc_daqp_ws ws[2];                /* [0] without, [1] with the rattle-space slots */
    tsc_daqp_set last, found, best;
    double tried[TSC_DAQP_MAX_RESOLVES + 2][TSC_NGROUPS_ALLOC]; /* patterns solved */
    double p[TSC_NGROUPS_ALLOC];
    double best_p[TSC_NGROUPS_ALLOC];
    uint32_t fallbacks;               /* cycles answered by the interior point */
    int32_t ready;                    /* both workspaces set up */
} tsc_daqp_ctx;

/* Set up both workspaces (from tsc_init). Returns 0, or -1 when DAQP's set-up failed or the
 * arena is smaller than TSC_DAQP_ARENA_NEED (export.daqp_arena_doubles, checked against what
 * the set-up takes by the tests; DAQP itself does not check its allocations, so it is not
 * called then); on -1 every cycle is answered by the interior point. */
int tsc_daqp_setup(tsc_daqp_ctx *d);

/* One cycle on the QP of tsc.c's build_rows (w: g2, b_const, b_var, p, x0, the rattle rows
 * after the box rows, near_idx). Returns 1 with U_out (TSC_NU) the best answer, its u_0 clipped
 * into [box_lo, box_hi]; 0 when the interior point must answer (the warm start is dropped). */
int tsc_daqp_solve(tsc_daqp_ctx *d, const tsc_work *w, const double box_lo[4],
                   const double box_hi[4], int n_rs, double U_out[TSC_NU], int32_t *iters,
                   int32_t *switches);

/* Allocation requests DAQP made outside a set-up since the library was loaded (must be 0). */
uint32_t tsc_daqp_refused(void);

#endif /* TSC_DAQP_H */
