/* DAQP path of the generated MPC: controller/mpc/daqp_solver.py (DaqpSolver) in C, the same
 * steps in the same order (tsc_daqp.h). Passivity row i of group g = i / TSC_R has its side
 * in its bounds: p_g = +1: A_plus U >= b_const + b_var; p_g = -1: A_plus U <= b_var - b_const.
 * Rows: the u_0 box (DAQP simple bounds), the passivity rows, then the rattle slots. */
#include <math.h>
#include <string.h>

#include "tsc.h"
#include "tsc_data.h"
#include "api.h"   /* DAQP: setup_daqp, daqp_solve */
#include "utils.h" /* DAQP: daqp_update_ldp */

#define DQ_INF 1e30        /* DAQP_INF */
#define DQ_FEAS_TOL 1e-5   /* accepted primal violation of an answer */
#define DQ_TIE_TOL 1e-9    /* relative objective decrease a re-solved pattern must bring */
#define DQ_NSET (4 + TSC_NPASS)
#define DQ_OPTIMAL(flag) ((flag) == 1 || (flag) == 2)

/* ------------------------------------------------------------------ arena (no heap) */
static tsc_arena *arena_open = 0; /* the arena of the set-up in progress (tsc_init only) */
static uint32_t arena_refused = 0;

void *tsc_arena_malloc(size_t size)
{
    size_t n = (size + sizeof(double) - 1) / sizeof(double);
    void *ptr;
    if (arena_open == 0) {
        arena_refused += 1;
        return 0;
    }
    if (n == 0) {
        n = 1;
    }
    if (n > (size_t)TSC_DAQP_ARENA_DOUBLES - arena_open->used) {
        arena_open->overflow += 1;
        return 0;
    }
    ptr = &arena_open->pool[arena_open->used];
    arena_open->used += (uint32_t)n;
    return ptr;
}

void *tsc_arena_calloc(size_t count, size_t size)
{
    void *ptr = (size != 0 && count > (size_t)-1 / size) ? 0 : tsc_arena_malloc(count * size);
    if (ptr != 0) {
        memset(ptr, 0, count * size);
    }
    return ptr;
}

void tsc_arena_free(void *ptr) { (void)ptr; } /* released as a whole by the next tsc_init */

uint32_t tsc_daqp_refused(void) { return arena_refused; }

uint32_t tsc_daqp_arena_bytes(const tsc_ctx *ctx)
{
    return (uint32_t)(ctx->daqp.arena.used * sizeof(double));
}

/* ------------------------------------------------------------------ set-up */
static int ws_setup(tsc_daqp_ws *s, double *H2, int slots)
{
    int i;
    s->slots = slots;
    s->m = DQ_NSET + slots;
    for (i = 0; i < TSC_NPASS * TSC_NU; ++i) { /* the tables may be float (emit table_type) */
        s->A[i] = (double)tsc_A_plus[i];
    }
    for (i = 0; i < TSC_RS_MAX + 1; ++i) {
        s->slot_content[i] = -1;
    }
    for (i = 0; i < s->m; ++i) {
        s->bu[i] = DQ_INF;
        s->bl[i] = -DQ_INF;
        s->sense[i] = 0;
    }
    s->qp.n = TSC_NU;
    s->qp.m = s->m;
    s->qp.ms = 4;
    s->qp.H = H2;
    s->qp.f = s->f;
    s->qp.A = s->A;
    s->qp.bupper = s->bu;
    s->qp.blower = s->bl;
    s->qp.sense = s->sense;
    s->qp.break_points = 0;
    s->qp.nh = 0;
    s->qp.problem_type = 0;
    if (setup_daqp(&s->qp, &s->work, 0) < 0 || s->work.settings == 0) {
        return -1;
    }
    s->work.settings->iter_limit = TSC_DAQP_MAX_ITER;
    s->iter_limit = TSC_DAQP_MAX_ITER;
    s->ready = 1;
    return 0;
}

int tsc_daqp_setup(tsc_daqp_ctx *d)
{
    int ok, i;
    memset(d, 0, sizeof(*d));
    for (i = 0; i < TSC_NU * TSC_NU; ++i) {
        d->H2[i] = (double)tsc_H2[i];
    }
    if (TSC_DAQP_ARENA_DOUBLES < TSC_DAQP_ARENA_NEED) { /* DAQP does not check its mallocs */
        return -1;
    }
    arena_open = &d->arena;
    ok = ws_setup(&d->ws[0], d->H2, 0) == 0 && ws_setup(&d->ws[1], d->H2, TSC_RS_MAX) == 0;
    arena_open = 0;
    d->ready = ok && d->arena.overflow == 0;
    return d->ready ? 0 : -1;
}

/* ------------------------------------------------------------------ one solve */
/* Rattle rows of this cycle into the slots whose content changed; 1 if A changed. */
static int load_rattle(tsc_daqp_ws *s, const tsc_work *w, int n_rs)
{
    int i, j, changed = 0;
    for (i = 0; i < s->slots; ++i) {
        int32_t want = (i < n_rs) ? w->near_idx[i] : -1;
        if (want >= 0 && want != s->slot_content[i]) {
            for (j = 0; j < TSC_NU; ++j) {
                s->A[(TSC_NPASS + i) * TSC_NU + j] = w->A[(TSC_NPASS + 8 + i) * TSC_NU + j];
            }
            s->slot_content[i] = want;
            changed = 1;
        }
    }
    return changed;
}

/* Bounds of every row for side pattern p (infinite on the side p moves away from). */
static void set_bounds(tsc_daqp_ws *s, const tsc_work *w, const double box_lo[4],
                       const double box_hi[4], const double *p, int n_rs)
{
    int i;
    for (i = 0; i < 4; ++i) {
        s->bl[i] = box_lo[i];
        s->bu[i] = box_hi[i];
    }
    for (i = 0; i < TSC_NPASS; ++i) {
        int neg = p[i / TSC_R] < 0.0;
        s->bl[4 + i] = neg ? -DQ_INF : w->b_const[i] + w->b_var[i];
        s->bu[4 + i] = neg ? w->b_var[i] - w->b_const[i] : DQ_INF;
    }
    for (i = 0; i < s->slots; ++i) {
        s->bl[DQ_NSET + i] = (i < n_rs) ? w->b[TSC_NPASS + 8 + i] : -DQ_INF;
    }
}

/* Mark start's constraints active (a passivity row only where its group kept its side);
 * cold without a start. Returns 1 if any is marked. */
static int set_sense(tsc_daqp_ws *s, const tsc_daqp_set *start, const double *p,
                     const tsc_work *w, int n_rs)
{
    int i, j, any = 0;
    memset(s->sense, 0, sizeof(int) * (size_t)s->m);
    if (start == 0 || !start->valid) {
        return 0;
    }
    for (i = 0; i < DQ_NSET; ++i) {
        int32_t code = start->codes[i];
        s->sense[i] = (i < 4 || (double)code == p[(i - 4) / TSC_R] + 2.0) ? code : 0;
    }
    for (i = 0; s->slots > 0 && i < n_rs; ++i) {
        for (j = 0; j < start->n_rs; ++j) {
            if (start->rs[j] == w->near_idx[i]) {
                s->sense[DQ_NSET + i] = 3;
            }
        }
    }
    for (i = 0; i < s->m; ++i) {
        any |= s->sense[i] != 0;
    }
    return any;
}

/* Update DAQP (f when given, A when a_changed, bounds, sense) and solve; DAQP's exit flag. */
static int run(tsc_daqp_ws *s, const double *f, int a_changed, int iter_limit, int *iters,
               double *fval)
{
    DAQPResult res;
    int mask = DAQP_UPDATE_d | DAQP_UPDATE_sense, code;
    *iters = 0;
    *fval = DQ_INF;
    if (iter_limit != s->iter_limit) {
        s->work.settings->iter_limit = iter_limit;
        s->iter_limit = iter_limit;
    }
    if (f != 0) {
        memcpy(s->f, f, sizeof(s->f));
        mask |= DAQP_UPDATE_v;
    }
    if (a_changed) {
        mask |= DAQP_UPDATE_M;
    }
    code = daqp_update_ldp(mask, &s->work, &s->qp);
    if (code < 0) {
        return code;
    }
    memset(&res, 0, sizeof(res));
    res.x = s->x;
    res.lam = s->lam;
    daqp_solve(&res, &s->work);
    *iters = res.iter;
    *fval = res.fval;
    return res.exitflag;
}

/* Largest bound violation of x over every row (<= 0 if feasible). */
static double violation(const tsc_daqp_ws *s, const double *x)
{
    double worst = -INFINITY;
    int i, j;
    for (i = 0; i < s->m; ++i) {
        double r = 0.0;
        if (i < 4) {
            r = x[i];
        } else {
            for (j = 0; j < TSC_NU; ++j) {
                r += s->A[(i - 4) * TSC_NU + j] * x[j];
            }
        }
        worst = fmax(worst, fmax(s->bl[i] - r, r - s->bu[i]));
    }
    return worst;
}

/* The answer's active set by meaning: lam < 0 a lower bound (3), > 0 an upper one (1). */
static void working_set(tsc_daqp_set *out, const tsc_daqp_ws *s, const tsc_work *w, int n_rs)
{
    int i;
    for (i = 0; i < DQ_NSET; ++i) {
        out->codes[i] = (s->lam[i] < 0.0) ? 3 : ((s->lam[i] > 0.0) ? 1 : 0);
    }
    out->n_rs = 0;
    for (i = 0; s->slots > 0 && i < n_rs; ++i) {
        if (s->lam[DQ_NSET + i] != 0.0) {
            out->rs[out->n_rs++] = w->near_idx[i];
        }
    }
    memcpy(out->U, s->x, sizeof(out->U));
    out->valid = 1;
}

/* The side each group follows at U: sign of Mgx x0 + MgU U (>= 0: +1). */
static void group_pattern(const tsc_work *w, const double *U, double *p_out)
{
    int g, j;
    for (g = 0; g < TSC_NGROUPS; ++g) {
        double v = 0.0;
        for (j = 0; j < TSC_NXE; ++j) {
            v += tsc_Mgx[g * TSC_NXE + j] * w->x0[j];
        }
        for (j = 0; j < TSC_NU; ++j) {
            v += tsc_MgU[g * TSC_NU + j] * U[j];
        }
        p_out[g] = (v >= 0.0) ? 1.0 : -1.0;
    }
}

static int tried_before(const tsc_daqp_ctx *d, int n_tried, const double *p)
{
    int t;
    for (t = 0; t < n_tried; ++t) {
        if (memcmp(d->tried[t], p, sizeof(double) * TSC_NGROUPS) == 0) {
            return 1;
        }
    }
    return 0;
}

/* ------------------------------------------------------------------ one cycle */
int tsc_daqp_solve(tsc_daqp_ctx *d, const tsc_work *w, const double box_lo[4],
                   const double box_hi[4], int n_rs, double U_out[TSC_NU], int32_t *iters,
                   int32_t *switches)
{
    tsc_daqp_ws *s = &d->ws[n_rs > 0];
    int a_changed, warm, it = 0, solves = 0, n_tried = 1, have_best = 0, i;
    const double *f = w->g2;
    double best_fval = DQ_INF;
    *iters = 0;
    *switches = 0;
    if (!d->ready) {
        d->fallbacks += 1;
        return 0;
    }
    a_changed = s->slots > 0 && load_rattle(s, w, n_rs);
    memcpy(d->p, w->p, sizeof(d->p));
    memcpy(d->tried[0], d->p, sizeof(d->p));
    warm = set_sense(s, TSC_DAQP_WARM ? &d->last : 0, d->p, w, n_rs);
    while (solves <= TSC_DAQP_MAX_RESOLVES) {
        int left = TSC_DAQP_MAX_ITER_CYCLE - it, n_it, flag;
        double fval;
        if (left < (solves ? TSC_DAQP_MIN_RESOLVE_ITER : 1)) {
            break;
        }
        set_bounds(s, w, box_lo, box_hi, d->p, n_rs);
        flag = run(s, f, a_changed, left < TSC_DAQP_MAX_ITER ? left : TSC_DAQP_MAX_ITER, &n_it,
                   &fval);
        f = 0;
        a_changed = 0;
        it += n_it;
        if (!DQ_OPTIMAL(flag) && warm && !have_best) { /* a rejected warm start: retry cold */
            warm = set_sense(s, 0, d->p, w, n_rs);
            continue;
        }
        solves += 1;
        if (!DQ_OPTIMAL(flag) || violation(s, s->x) > DQ_FEAS_TOL) {
            break;
        }
        working_set(&d->found, s, w, n_rs);
        if (!have_best || fval < best_fval - DQ_TIE_TOL * fmax(1.0, fabs(best_fval))) {
            d->best = d->found;
            memcpy(d->best_p, d->p, sizeof(d->p));
            best_fval = fval;
            have_best = 1;
        }
        group_pattern(w, s->x, d->p);
        if (tried_before(d, n_tried, d->p)) {
            break;
        }
        memcpy(d->tried[n_tried++], d->p, sizeof(d->p));
        warm = set_sense(s, &d->found, d->p, w, n_rs);
    }
    *iters = it;
    if (!have_best) {
        d->last.valid = 0;
        d->fallbacks += 1;
        return 0;
    }
    for (i = 0; i < 4; ++i) { /* u_0 stays realisable */
        d->best.U[i] = fmin(fmax(d->best.U[i], box_lo[i]), box_hi[i]);
    }
    for (i = 0; i < TSC_NGROUPS; ++i) {
        *switches += d->best_p[i] != w->p[i];
    }
    d->last = d->best;
    memcpy(U_out, d->best.U, sizeof(double) * TSC_NU);
    return 1;
}
