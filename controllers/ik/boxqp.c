/* Dense box-constrained QP:  min 1/2 x'Hx + g'x  s.t.  lo <= x <= hi.
 *
 * The compiled twin of boxqp.py (same algorithm, same results; the tests compare them):
 * a primal active-set method on the bounds that keeps its iterate feasible, warm-started
 * from `active` (0 free, -1 at lower, +1 at upper) and the last solution in `x`. Each pass
 * fixes the bounded variables, solves the free ones by Cholesky and steps towards that
 * solution as far as the box allows, the first bound in the way becoming active; at the
 * free block's minimiser it releases the bound whose multiplier has the wrong sign. The
 * cost falls at every step, so it cannot cycle (adding every violated bound at once could:
 * 205 budgets spent in a 10 s walk). H is symmetric positive definite, row-major n x n.
 *
 * work: at least n*n + 2*n doubles; iwork: at least n ints.
 * Returns the number of passes; -1 when the budget ran out (x is then clipped);
 * -2 when a free block could not be factored even with extra damping (x is then 0):
 * numerical trouble, e.g. NaN in H.
 */
#include <math.h>

static int mh_cholesky(int n, double *a) {
    /* in-place lower Cholesky of the row-major n x n matrix a; 0 on success */
    for (int j = 0; j < n; ++j) {
        double d = a[j * n + j];
        for (int k = 0; k < j; ++k) d -= a[j * n + k] * a[j * n + k];
        if (!(d > 0.0)) return -1;
        d = sqrt(d);
        a[j * n + j] = d;
        for (int i = j + 1; i < n; ++i) {
            double s = a[i * n + j];
            for (int k = 0; k < j; ++k) s -= a[i * n + k] * a[j * n + k];
            a[i * n + j] = s / d;
        }
    }
    return 0;
}

static void mh_cholesky_solve(int n, const double *l, double *b) {
    for (int i = 0; i < n; ++i) {
        double s = b[i];
        for (int k = 0; k < i; ++k) s -= l[i * n + k] * b[k];
        b[i] = s / l[i * n + i];
    }
    for (int i = n - 1; i >= 0; --i) {
        double s = b[i];
        for (int k = i + 1; k < n; ++k) s -= l[k * n + i] * b[k];
        b[i] = s / l[i * n + i];
    }
}

/* Solve the free block; on a numerically indefinite block, add damping as boxqp.py does. */
static int mh_solve_free(int n, const double *h, const int *free_idx, int nf, double *a, double *rhs,
                         double *rhs_copy) {
    static const double boosts[4] = {0.0, 1e-10, 1e-6, 1e-2};
    double scale = 1.0;
    for (int i = 0; i < nf; ++i) {
        double d = fabs(h[free_idx[i] * n + free_idx[i]]);
        if (d > scale) scale = d;
    }
    for (int i = 0; i < nf; ++i) rhs_copy[i] = rhs[i];
    for (int attempt = 0; attempt < 4; ++attempt) {
        for (int i = 0; i < nf; ++i)
            for (int j = 0; j < nf; ++j) a[i * nf + j] = h[free_idx[i] * n + free_idx[j]];
        for (int i = 0; i < nf; ++i) a[i * nf + i] += boosts[attempt] * scale;
        if (mh_cholesky(nf, a) == 0) {
            for (int i = 0; i < nf; ++i) rhs[i] = rhs_copy[i];
            mh_cholesky_solve(nf, a, rhs);
            return 0;
        }
    }
    for (int i = 0; i < nf; ++i) rhs[i] = 0.0;
    return -1;
}

int mh_box_qp(int n, const double *h, const double *g, const double *lo, const double *hi,
              signed char *active, double *x, double *work, int *iwork, int max_passes) {
    double gmax = 0.0;
    for (int i = 0; i < n; ++i)
        if (fabs(g[i]) > gmax) gmax = fabs(g[i]);
    int *free_idx = iwork;
    double *a = work, *rhs = work + n * n, *rhs_copy = work + n * n + n;
    /* a feasible start: the warm start's bounds, the last solution clipped into the box */
    for (int i = 0; i < n; ++i) {
        if (active[i] < 0) x[i] = lo[i];
        else if (active[i] > 0) x[i] = hi[i];
        else x[i] = x[i] < lo[i] ? lo[i] : (x[i] > hi[i] ? hi[i] : x[i]);
    }
    for (int pass = 1; pass <= max_passes; ++pass) {
        int nf = 0;
        for (int i = 0; i < n; ++i)
            if (active[i] == 0) free_idx[nf++] = i;
        if (nf > 0) {
            for (int f = 0; f < nf; ++f) {
                int i = free_idx[f];
                double s = -g[i];
                for (int j = 0; j < n; ++j)
                    if (active[j] != 0) s -= h[i * n + j] * x[j];
                rhs[f] = s;
            }
            if (mh_solve_free(n, h, free_idx, nf, a, rhs, rhs_copy) != 0) {
                for (int i = 0; i < n; ++i) x[i] = 0.0;
                return -2;
            }
            /* towards the free block's minimiser, as far as the box allows: the first bound
               in the way becomes active (one at a time: the cost falls every pass) */
            double alpha = 1.0;
            int blocking = -1;
            signed char side = 0;
            for (int f = 0; f < nf; ++f) {
                int i = free_idx[f];
                double step = rhs[f] - x[i];
                if (step < 0.0 && x[i] + step < lo[i]) {
                    double t = (lo[i] - x[i]) / step;
                    if (t < alpha) { alpha = t > 0.0 ? t : 0.0; blocking = i; side = -1; }
                } else if (step > 0.0 && x[i] + step > hi[i]) {
                    double t = (hi[i] - x[i]) / step;
                    if (t < alpha) { alpha = t > 0.0 ? t : 0.0; blocking = i; side = 1; }
                }
            }
            for (int f = 0; f < nf; ++f) {
                int i = free_idx[f];
                x[i] = blocking < 0 ? rhs[f] : x[i] + alpha * (rhs[f] - x[i]);
            }
            if (blocking >= 0) {
                active[blocking] = side;
                x[blocking] = side < 0 ? lo[blocking] : hi[blocking];
                continue;
            }
        }
        if (nf == n) return pass;
        /* at the minimiser with this active set: release the bound whose multiplier has the
           wrong sign the most, or stop when none has */
        int worst = -1;
        double worst_value = -INFINITY;
        for (int i = 0; i < n; ++i) {
            if (active[i] == 0) continue;
            double grad = g[i];
            for (int j = 0; j < n; ++j) grad += h[i * n + j] * x[j];
            double wrong = active[i] < 0 ? -grad : grad;
            if (wrong > worst_value) { worst_value = wrong; worst = i; }
        }
        if (worst_value <= 1e-12 * (1.0 + gmax)) return pass;
        active[worst] = 0;
    }
    for (int i = 0; i < n; ++i) x[i] = x[i] < lo[i] ? lo[i] : (x[i] > hi[i] ? hi[i] : x[i]);
    return -1;
}
