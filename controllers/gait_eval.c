/* The pattern generator's per-cycle evaluation (controllers/gait.py gait_reference),
 * compiled: what a cycle computes from what its phase planned.
 *
 * Python plans once per phase (and command): the phase, its soles, the swing's target, the
 * ZMP preview's segments (gait._preview). Each cycle then evaluates here the desired height
 * and its pendulum, the ZMP now, the plan's DCM by backward recursion over the preview, the
 * DCM tracking ZMP, the swing sole's pose and the knee-bend requests, and the pendulum's
 * next COM and DCM for gait_advance. Every expression is
 * gait.py's, operation by operation and in its order (built with -ffp-contract=off, the
 * same libm): the Python is the fallback without a compiler and the reference the tests
 * hold this to, bit for bit, on whole walks.
 */
#include <math.h>
#include <stdint.h>
#include "mh_layout.h"

enum { STAND = 0, SHIFT = 1, SINGLE = 2, DOUBLE_SUPPORT = 3, CLOSE = 4 }; /* GaitPhase */
enum { LEFT = 0, RIGHT = 1, BOTH = 2 };                                    /* Support */

#define GRAVITY_M_S2 9.8 /* com_zmp.GRAVITY_M_S2, the paper's g */
#define PI 3.141592653589793 /* math.pi */

/* the per-phase inputs, indices into `phase` (what Python writes when the plan changes) */
enum {
    P_PHASE, P_CYCLES, P_SUPPORT, P_CLOSING, P_HAS_TARGET,
    P_LEFT_X, P_LEFT_Y, P_LEFT_YAW, P_RIGHT_X, P_RIGHT_Y, P_RIGHT_YAW,
    P_TARGET_X, P_TARGET_Y, P_TARGET_YAW,
    P_HEIGHT, P_HAS_CEILING, P_CEILING, P_HAS_RATE, P_RATE, P_LOW, P_HIGH,
    P_DCM_GAIN, P_DT, P_SWING_HEIGHT, P_SWING_RELEASE, P_N_PREVIEW,
    P_COUNT
};
/* the per-cycle inputs, indices into `cycle` */
enum { C_CYCLE, C_COM_X, C_COM_Y, C_COM_Z, C_XI_X, C_XI_Y, C_ZETA, C_COUNT };
/* the outputs, indices into `out` */
enum {
    O_LEFT_X, O_LEFT_Y, O_LEFT_Z, O_LEFT_YAW, O_RIGHT_X, O_RIGHT_Y, O_RIGHT_Z, O_RIGHT_YAW,
    O_P_X, O_P_Y, O_P_Z, O_V_X, O_V_Y, O_V_Z, O_ZMP_X, O_ZMP_Y, O_ZETA,
    O_TORSO_YAW, O_KNEE_LEFT, O_KNEE_RIGHT, O_SUPPORT,
    O_NEXT_COM_X, O_NEXT_COM_Y, O_NEXT_COM_Z, O_NEXT_XI_X, O_NEXT_XI_Y, /* gait_advance's pendulum */
    O_COUNT
};

typedef struct {
    const double *phase;   /* [P_COUNT] */
    const double *preview; /* (n_preview, 5): duration, start x, y, end x, y */
    const double *cycle;   /* [C_COUNT] */
    double *out;           /* [O_COUNT] */
} mh_gait;

#define MH_GAIT_FIELDS(X) X(mh_gait, phase) X(mh_gait, preview) X(mh_gait, cycle) X(mh_gait, out)
MH_LAYOUT(mh_gait, MH_GAIT_FIELDS)

/* the buffers' sizes, for gait_compiled.py to check its own against at load */
void mh_gait_sizes(int64_t *out) {
    out[0] = P_COUNT, out[1] = C_COUNT, out[2] = O_COUNT;
}

/* Python's max(a, b) and min(a, b): the first argument unless the second is beyond it */
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

static double smoothstep(double x) {
    x = py_min(py_max(x, 0.0), 1.0);
    return x * x * (3.0 - 2.0 * x);
}

/* gait._dcm_step: one step of the backward recursion of xi over a ZMP segment */
static void dcm_step(double *xi_x, double *xi_y, double duration, double start_x, double start_y,
                     double end_x, double end_y, double zeta) {
    double slope_x = duration > 0 ? (end_x - start_x) / duration : 0.0;
    double slope_y = duration > 0 ? (end_y - start_y) / duration : 0.0;
    double decay = exp(-zeta * duration);
    double x = start_x + slope_x / zeta + decay * (*xi_x - end_x - slope_x / zeta);
    double y = start_y + slope_y / zeta + decay * (*xi_y - end_y - slope_y / zeta);
    *xi_x = x;
    *xi_y = y;
}

void mh_gait_reference(const mh_gait *g) {
    const double *p = g->phase, *c = g->cycle;
    double *out = g->out;
    const int phase = (int)p[P_PHASE], support = (int)p[P_SUPPORT];
    const double cycle = c[C_CYCLE], cycles = p[P_CYCLES], dt_s = p[P_DT];
    const double lx = p[P_LEFT_X], ly = p[P_LEFT_Y], rx = p[P_RIGHT_X], ry = p[P_RIGHT_Y];
    /* desired_height: the command under the ceiling, reached at the rate */
    double height = p[P_HEIGHT];
    if (p[P_HAS_CEILING] != 0.0) height = py_min(height, p[P_CEILING]);
    if (p[P_HAS_RATE] != 0.0) {
        double last = c[C_COM_Z], step = p[P_RATE] * dt_s;
        height = last + py_min(py_max(height - last, -step), step);
    }
    const double zeta = sqrt(GRAVITY_M_S2 / py_max(py_min(py_max(height, p[P_LOW]), p[P_HIGH]), 1e-3));
    /* _zmp_plan and _dcm_now */
    double zmp_x, zmp_y, plan_x, plan_y;
    const double centre_x = 0.5 * (lx + rx), centre_y = 0.5 * (ly + ry);
    const double sole_x = support == LEFT ? lx : rx, sole_y = support == LEFT ? ly : ry;
    if (phase == STAND) {
        zmp_x = plan_x = centre_x;
        zmp_y = plan_y = centre_y;
    } else {
        const double progress = cycle / cycles, remaining_s = (cycles - cycle) * dt_s;
        double start_x, start_y, end_x = sole_x, end_y = sole_y;
        if (phase == CLOSE) {
            start_x = sole_x, start_y = sole_y, end_x = centre_x, end_y = centre_y;
        } else if (phase == SINGLE) {
            start_x = sole_x, start_y = sole_y;
        } else if (phase == SHIFT) {
            start_x = centre_x, start_y = centre_y;
        } else { /* double support: from the other sole */
            start_x = support == LEFT ? rx : lx, start_y = support == LEFT ? ry : ly;
        }
        zmp_x = start_x + (end_x - start_x) * progress;
        zmp_y = start_y + (end_y - start_y) * progress;
        const int64_t n = phase == CLOSE ? 0 : (int64_t)p[P_N_PREVIEW];
        double xi_x = end_x, xi_y = end_y; /* first.end, without a preview */
        if (n > 0) {
            const double *last = g->preview + 5 * (n - 1);
            xi_x = last[3], xi_y = last[4];
            for (int64_t k = n - 1; k >= 0; --k) {
                const double *s = g->preview + 5 * k;
                dcm_step(&xi_x, &xi_y, s[0], s[1], s[2], s[3], s[4], zeta);
            }
        }
        dcm_step(&xi_x, &xi_y, remaining_s, zmp_x, zmp_y, end_x, end_y, zeta);
        plan_x = xi_x, plan_y = xi_y;
    }
    /* the DCM tracking */
    const double com_x = c[C_COM_X], com_y = c[C_COM_Y];
    double xi_x = c[C_XI_X], xi_y = c[C_XI_Y];
    if (zeta != c[C_ZETA]) { /* a new height: same COM velocity, on the new pendulum */
        double ratio = c[C_ZETA] / zeta;
        xi_x = com_x + ratio * (xi_x - com_x), xi_y = com_y + ratio * (xi_y - com_y);
    }
    const double grow = exp(zeta * dt_s), shrink = exp(-p[P_DCM_GAIN] * zeta * dt_s);
    const double gain = grow - shrink, denominator = grow - 1.0;
    out[O_ZMP_X] = zmp_x + (xi_x - plan_x) * gain / denominator;
    out[O_ZMP_Y] = zmp_y + (xi_y - plan_y) * gain / denominator;
    /* the soles: planted, or the swing's pose */
    double left[3] = {lx, ly, 0.0}, right[3] = {rx, ry, 0.0};
    double left_yaw = p[P_LEFT_YAW], right_yaw = p[P_RIGHT_YAW];
    int reference_support = BOTH;
    if (phase == SINGLE && p[P_HAS_TARGET] != 0.0) {
        reference_support = support;
        const double tau = cycle / cycles;
        const double sx = support == LEFT ? rx : lx, sy = support == LEFT ? ry : ly;
        const double syaw = support == LEFT ? p[P_RIGHT_YAW] : p[P_LEFT_YAW];
        const double s = tau * tau * tau * (10 - 15 * tau + 6 * tau * tau); /* quintic smoothstep */
        double *swing = support == LEFT ? right : left;
        swing[0] = sx + (p[P_TARGET_X] - sx) * s;
        swing[1] = sy + (p[P_TARGET_Y] - sy) * s;
        swing[2] = p[P_SWING_HEIGHT] * 0.5 * (1 - cos(2 * PI * tau));
        const double yaw = syaw + (p[P_TARGET_YAW] - syaw) * s;
        if (support == LEFT) right_yaw = yaw;
        else left_yaw = yaw;
    }
    for (int k = 0; k < 3; ++k) out[O_LEFT_X + k] = left[k], out[O_RIGHT_X + k] = right[k];
    out[O_LEFT_YAW] = left_yaw, out[O_RIGHT_YAW] = right_yaw;
    out[O_P_X] = com_x, out[O_P_Y] = com_y, out[O_P_Z] = height;
    out[O_V_X] = zeta * (xi_x - com_x), out[O_V_Y] = zeta * (xi_y - com_y), out[O_V_Z] = 0.0;
    out[O_ZETA] = zeta;
    out[O_TORSO_YAW] = 0.5 * (left_yaw + right_yaw);
    out[O_SUPPORT] = reference_support;
    /* _knee_bends */
    double bend[2] = {0.0, 0.0};
    if (support != BOTH) {
        const double progress = cycle / cycles;
        const int swing = support == LEFT ? RIGHT : LEFT;
        if (phase == SHIFT) {
            bend[swing] = smoothstep(progress);
        } else if (phase == SINGLE) {
            const double release_start = 1.0 - p[P_SWING_RELEASE];
            bend[swing] = 1.0 - smoothstep((progress - release_start) / p[P_SWING_RELEASE]);
        } else if (phase == DOUBLE_SUPPORT && p[P_CLOSING] == 0.0) {
            bend[swing] = smoothstep(progress);
        }
    }
    out[O_KNEE_LEFT] = bend[LEFT], out[O_KNEE_RIGHT] = bend[RIGHT];
    /* gait_advance: the pendulum over one cycle with the ZMP held, from this reference */
    const double zmp_x1 = out[O_ZMP_X], zmp_y1 = out[O_ZMP_Y];
    const double xi_x1 = out[O_P_X] + out[O_V_X] / zeta, xi_y1 = out[O_P_Y] + out[O_V_Y] / zeta;
    const double grow1 = exp(zeta * dt_s), sinh1 = sinh(zeta * dt_s), decay1 = exp(-zeta * dt_s);
    out[O_NEXT_COM_X] = zmp_x1 + (xi_x1 - zmp_x1) * sinh1 + (com_x - zmp_x1) * decay1;
    out[O_NEXT_COM_Y] = zmp_y1 + (xi_y1 - zmp_y1) * sinh1 + (com_y - zmp_y1) * decay1;
    out[O_NEXT_COM_Z] = out[O_P_Z];
    out[O_NEXT_XI_X] = zmp_x1 + (xi_x1 - zmp_x1) * grow1;
    out[O_NEXT_XI_Y] = zmp_y1 + (xi_y1 - zmp_y1) * grow1;
}
