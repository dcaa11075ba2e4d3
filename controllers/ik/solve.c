/* One IK solve: the compiled twin of IkSolver._solve_python (solver.py) — the same
 * iterations, tests and stopping rules, in one call instead of ~15 Python/numpy calls
 * per iteration. It drives the CasADi-generated kernels ik_step, ik_errors and ik_advance
 * (same library) and the box QP (boxqp.c) on buffers owned by the Python IkData; the
 * tests check that both twins give the same configurations and iteration counts.
 */
#include <math.h>
#include "mh_layout.h"
#include <stdint.h>

typedef long long mh_int;
typedef int (*mh_kernel)(const double **arg, double **res, mh_int *iw, double *w, int mem);

int mh_box_qp(int n, const double *h, const double *g, const double *lo, const double *hi,
              signed char *active, double *x, double *work, int *iwork, int max_passes);

typedef struct {
    void *fn;       /* mh_kernel */
    void *arg;      /* const double ** */
    void *res;      /* double ** */
    void *iw;       /* mh_int * */
    void *w;        /* double * */
} mh_call;

/* Field order and types mirror the ctypes Structure in solver.py. */
typedef struct {
    mh_call step, errors, advance;
    int nq, nv, n_joints, n_level0, max_iterations, max_passes, use_step_bound, pad;
    double step_tol2, feas_tol, task_tol, carry2, accel_dt2;
    double *q, *q_next, *lam, *lam_next, *hessian, *gradient, *step_lo, *step_hi, *dv;
    double *stats, *error_stats, *joint_lo, *joint_hi, *q_lower, *q_upper, *step_bound;
    signed char *active;
    double *qp_work;
    int *qp_iwork;
    double *q_start, *last_motion;
} mh_ik_solver;

static void mh_run(const mh_call *c) {
    ((mh_kernel)c->fn)((const double **)c->arg, (double **)c->res, (mh_int *)c->iw, (double *)c->w, 0);
}

/* The largest step towards a bound at distance d that can still stop in time when the
 * step may change by at most h = a dt^2 per solve: s + (s - h) + ... <= d. */
static double mh_braking_step(double d, double h) {
    return d > 0.0 ? h * (sqrt(0.25 + 2.0 * d / h) - 0.5) : 0.0;
}

/* The per-solve box on the joints: limits, the step bound and, with an acceleration
 * step h = a dt^2 (0: none), braking before bounds and |step - last step| <= h
 * (where both cannot hold, the bounds win). */
static void mh_joint_box(mh_ik_solver *s, double h) {
    const double *joints = s->q_start;
    for (int j = 0; j < s->n_joints; ++j) {
        double q = joints[j], v = s->step_bound[j];
        double lo = fmax(q - v, s->q_lower[j]);
        double hi = fmin(q + v, s->q_upper[j]);
        if (h > 0.0) {
            lo = fmax(lo, q - mh_braking_step(q - s->q_lower[j], h));
            hi = fmin(hi, q + mh_braking_step(s->q_upper[j] - q, h));
            double alo = fmax(lo, q + s->last_motion[j] - h);
            double ahi = fmin(hi, q + s->last_motion[j] + h);
            if (alo <= ahi) { lo = alo; hi = ahi; }
        }
        s->joint_lo[j] = fmin(lo, q + v); /* a bound moved past the */
        s->joint_hi[j] = fmax(hi, q - v); /* joint: at full speed */
    }
}

/* Up to `budget` damped Gauss-Newton steps; returns 1 when it stopped (met, vanished,
 * carried over or trouble), 0 when the budget ran out. */
static int mh_iterate(mh_ik_solver *s, int budget, int *iterations, int *trouble, int *from_errors) {
    const double *joints = s->q + 7;
    *from_errors = 0;
    for (int it = 0; it < budget; ++it) {
        mh_run(&s->step);
        *from_errors = 0;
        if (s->stats[1] < s->feas_tol && s->stats[2] < s->task_tol) return 1;
        for (int j = 0; j < s->n_joints; ++j) {
            s->step_lo[6 + j] = s->joint_lo[j] - joints[j];
            s->step_hi[6 + j] = s->joint_hi[j] - joints[j];
        }
        int passes = mh_box_qp(s->nv, s->hessian, s->gradient, s->step_lo, s->step_hi, s->active, s->dv,
                               s->qp_work, s->qp_iwork, s->max_passes);
        double step2 = 0.0;
        for (int i = 0; i < s->nv; ++i) step2 += s->dv[i] * s->dv[i];
        if (passes == -2 || !isfinite(step2)) { *trouble = 1; return 1; }
        if (step2 < s->step_tol2) return 1;
        mh_run(&s->advance);
        for (int i = 0; i < s->nq; ++i) s->q[i] = s->q_next[i];
        for (int i = 0; i < s->n_level0; ++i) s->lam[i] = s->lam_next[i];
        ++*iterations;
        if (step2 < s->carry2 && s->stats[1] < s->feas_tol) {
            mh_run(&s->errors);
            *from_errors = 1;
            return 1;
        }
    }
    mh_run(&s->errors); /* the budget ran out after a step: measure the errors there */
    *from_errors = 1;
    return 0;
}

/* Acceleration limits tried in turn while the soles cannot be held within them: the
 * limit gives way to level 0 gradually, and only last of all completely. */
static const double mh_relax[] = {1.0, 2.0, 4.0, 8.0, 0.0};

/* out[0] iterations (steps applied), out[1] numerical trouble, out[2] 1 if the final
 * residual is ik_errors' (the last step moved q), 0 if it is ik_step's, out[3] how many
 * times the acceleration limit was relaxed. */
int mh_ik_solve(mh_ik_solver *s, int *out) {
    for (int j = 0; j < s->n_joints; ++j) s->q_start[j] = s->q[7 + j];
    int with_accel = s->use_step_bound && s->accel_dt2 > 0.0;
    int iterations = 0, trouble = 0, from_errors = 0, relaxed = 0;
    int passes = with_accel ? (int)(sizeof mh_relax / sizeof mh_relax[0]) : 1;
    for (int pass = 0; pass < passes; ++pass) {
        if (s->use_step_bound) mh_joint_box(s, with_accel ? mh_relax[pass] * s->accel_dt2 : 0.0);
        mh_iterate(s, s->max_iterations, &iterations, &trouble, &from_errors);
        const double *final = from_errors ? s->error_stats : s->stats;
        if (trouble || final[1] < s->feas_tol) break;
        if (pass + 1 < passes) ++relaxed;
    }
    for (int j = 0; j < s->n_joints; ++j) s->last_motion[j] = s->q[7 + j] - s->q_start[j];
    out[0] = iterations;
    out[1] = trouble;
    out[2] = from_errors;
    out[3] = relaxed;
    return 0;
}

/* ---- the layouts the ctypes mirrors in solver.py are checked against at load ---- */

#define MH_CALL_FIELDS(X) \
    X(mh_call, fn) X(mh_call, arg) X(mh_call, res) X(mh_call, iw) X(mh_call, w)
MH_LAYOUT(mh_call, MH_CALL_FIELDS)

#define MH_IK_SOLVER_FIELDS(X) \
    X(mh_ik_solver, step) X(mh_ik_solver, errors) X(mh_ik_solver, advance) X(mh_ik_solver, nq) \
    X(mh_ik_solver, nv) X(mh_ik_solver, n_joints) X(mh_ik_solver, n_level0) \
    X(mh_ik_solver, max_iterations) X(mh_ik_solver, max_passes) X(mh_ik_solver, use_step_bound) \
    X(mh_ik_solver, pad) X(mh_ik_solver, step_tol2) X(mh_ik_solver, feas_tol) \
    X(mh_ik_solver, task_tol) X(mh_ik_solver, carry2) X(mh_ik_solver, accel_dt2) \
    X(mh_ik_solver, q) X(mh_ik_solver, q_next) X(mh_ik_solver, lam) X(mh_ik_solver, lam_next) \
    X(mh_ik_solver, hessian) X(mh_ik_solver, gradient) X(mh_ik_solver, step_lo) \
    X(mh_ik_solver, step_hi) X(mh_ik_solver, dv) X(mh_ik_solver, stats) \
    X(mh_ik_solver, error_stats) X(mh_ik_solver, joint_lo) X(mh_ik_solver, joint_hi) \
    X(mh_ik_solver, q_lower) X(mh_ik_solver, q_upper) X(mh_ik_solver, step_bound) \
    X(mh_ik_solver, active) X(mh_ik_solver, qp_work) X(mh_ik_solver, qp_iwork) \
    X(mh_ik_solver, q_start) X(mh_ik_solver, last_motion)
MH_LAYOUT(mh_ik_solver, MH_IK_SOLVER_FIELDS)
