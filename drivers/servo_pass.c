/* The CAN drivers' per-cycle numbers in one pass each (drivers/servo_pass.py loads this).
 *
 * Python receives and sends the frames (python-can); everything per servo between them is
 * here, over the same numpy arrays the numpy path uses (ServoArrays, RobotDriver):
 *
 *   mh_servo_decode   this cycle's replies decoded, checked and taken (decode_fresh)
 *   mh_servo_account  the end of a cycle: missing replies, silence, new faults (account)
 *   mh_servo_begin    a cycle's receive begins (begin_replies)
 *   mh_servo_sent     a command went to every servo of a block (note_sent)
 *   mh_servo_all_silent  every servo of a block silent: a stall
 *   mh_fill_command_rows  a cycle's command rows from its joint targets (CanRobot)
 *   mh_encode         the robot's commands: joint limits, joint -> servo frame, finite check, MIT frames
 *   mh_joint_state    the latest replies in joint terms
 *   mh_encode_replies, mh_decode_commands   the emulated servos' side of both
 *
 * The quantisation is the firmware's single-precision maths, operation by operation, as
 * in mit_protocol.py (built with -ffp-contract=off: no fused multiply-add). The numpy
 * path is the fallback without a compiler and the reference the tests hold this against.
 */
#include <math.h>
#include "mh_layout.h"
#include <stdint.h>

/* a contiguous block of n servos: pointers into one ServoArrays' arrays */
typedef struct {
    int64_t n;
    const int64_t *id_nibble;
    const double *p_low, *p_high;              /* believable positions, servo frame */
    const uint8_t *known_state, *error_state;  /* [16] over the 4-bit state code */
    const float *reply_lo, *reply_span;        /* (3, n): p, v, t */
    const float *reply_steps;                  /* [3] */
    const uint8_t *raw;                        /* (n, 8) the replies' bytes */
    uint8_t *awaiting, *fresh, *late_taken, *expect_enabled, *faulted, *silent, *ever_replied;
    double *position_rad, *velocity_rad_s, *torque_nm, *temperature_c;
    int64_t *state, *unanswered, *missing;
    double *unanswered_since_s;
    int8_t *rejected;   /* out: 0, or why a reply was not believed (1 id, 2 state, 3 range) */
    uint8_t *new_fault; /* out: servos that fault this cycle */
    int64_t *alone;     /* unanswered commands left in cycles in which the servo's bus answered */
    const int64_t *bus_of; /* the bus of each servo, 0 .. n - 1 */
    uint8_t *heard;     /* scratch, per bus: a servo of it answered this cycle */
    uint8_t *late_pending; /* a late reply's bytes kept for the next cycle's decode */
} mh_servo_block;

static uint64_t word_of(const uint8_t *frame) {
    uint64_t word = 0;
    for (int k = 0; k < 8; ++k) word = (word << 8) | frame[k];
    return word;
}

static double dequantise(uint64_t code, float lo, float span, float steps) {
    float scaled = (float)code * span; /* each step rounded to float32, as the firmware */
    scaled = scaled / steps;
    scaled = scaled + lo;
    return (double)scaled;
}

/* float_to_uint of the firmware: clamped in double, then every step rounded to float32 */
static uint64_t quantise(double v, double lo64, double hi64, float lo32, float steps32, float span32) {
    const double clamped = v < lo64 ? lo64 : (v > hi64 ? hi64 : v);
    float x = (float)clamped;
    x = x - lo32;
    x = x * steps32;
    x = x / span32;
    return (uint64_t)x;
}

/* Returns how many fresh replies were not believed (their `rejected` says why; they are
 * no longer fresh). The first failing check names it: the id nibble, then the state code,
 * then the position. */
int64_t mh_servo_decode(const mh_servo_block *b) {
    const int64_t n = b->n;
    int64_t bad = 0;
    for (int64_t i = 0; i < n; ++i) {
        b->rejected[i] = 0;
        if (!b->fresh[i]) continue;
        const uint64_t word = word_of(b->raw + 8 * i);
        const int64_t d0 = (int64_t)(word >> 56);
        const int64_t state = d0 >> 4;
        const double p = dequantise((word >> 40) & 0xFFFF, b->reply_lo[i], b->reply_span[i], b->reply_steps[0]);
        int8_t why = 0;
        if ((d0 & 0xF) != b->id_nibble[i]) why = 1;
        else if (!b->known_state[state & 0xF]) why = 2;
        else if (p < b->p_low[i] || p > b->p_high[i]) why = 3;
        if (why) {
            b->rejected[i] = why;
            b->fresh[i] = 0;
            ++bad;
            continue;
        }
        b->position_rad[i] = p;
        b->velocity_rad_s[i] = dequantise((word >> 28) & 0xFFF, b->reply_lo[n + i], b->reply_span[n + i], b->reply_steps[1]);
        b->torque_nm[i] = dequantise((word >> 16) & 0xFFF, b->reply_lo[2 * n + i], b->reply_span[2 * n + i], b->reply_steps[2]);
        b->state[i] = state;
        b->temperature_c[i] = (double)((word >> 8) & 0xFF);
        b->ever_replied[i] = 1;
    }
    return bad;
}

/* Unanswered commands counted missing; a fresh answer to this cycle's command clears the
 * servo's unanswered counts; silence by the policy (N commands unanswered over at least T:
 * `silent`, what a stall is made of), the servo's own when N of them were left in cycles in
 * which its bus answered (`alone`); a fresh reply with an error code, or disabled while
 * enabled is expected. Returns how many servos fault now (`new_fault`; each latches once:
 * `faulted` is the caller's to set). */
int64_t mh_servo_account(const mh_servo_block *b, double now_s, int64_t silent_commands, double silent_s) {
    int64_t count = 0;
    for (int64_t i = 0; i < b->n; ++i) b->heard[i] = 0;
    for (int64_t i = 0; i < b->n; ++i)
        if (b->fresh[i]) b->heard[b->bus_of[i]] = 1;
    for (int64_t i = 0; i < b->n; ++i) {
        b->missing[i] += b->awaiting[i];
        b->awaiting[i] = 0;
        const int fresh = b->fresh[i];
        if (fresh && !b->late_taken[i]) b->unanswered[i] = b->alone[i] = 0;
        if (b->unanswered[i] > 0 && b->heard[b->bus_of[i]]) ++b->alone[i];
        const int silent = b->unanswered[i] >= silent_commands && now_s - b->unanswered_since_s[i] >= silent_s;
        b->silent[i] = (uint8_t)silent;
        const int error = fresh && b->error_state[b->state[i] & 0xF];
        const int disabled = fresh && b->state[i] == 0 && b->expect_enabled[i];
        const int fault = ((silent && b->alone[i] >= silent_commands) || error || disabled) && !b->faulted[i];
        b->new_fault[i] = (uint8_t)fault;
        count += fault;
    }
    return count;
}

/* Whether every servo of the block is silent (a stall); false for an empty block. */
int64_t mh_servo_all_silent(const mh_servo_block *b) {
    for (int64_t i = 0; i < b->n; ++i)
        if (!b->silent[i]) return 0;
    return b->n > 0;
}

/* A cycle's receive begins: the late replies taken since the last one are its first data
 * (begin_replies). */
void mh_servo_begin(const mh_servo_block *b) {
    for (int64_t i = 0; i < b->n; ++i) {
        b->fresh[i] = b->late_taken[i] = b->late_pending[i];
        b->late_pending[i] = 0;
    }
}

/* A command (or special frame) went to every servo of the block at now_s. */
void mh_servo_sent(const mh_servo_block *b, double now_s) {
    for (int64_t i = 0; i < b->n; ++i) {
        if (++b->unanswered[i] == 1) b->unanswered_since_s[i] = now_s;
        b->awaiting[i] = 1;
    }
}

/* the robot's commands, every bus at once (RobotDriver) */
typedef struct {
    int64_t n;
    const double *joint_rows;             /* (5, n) q, dq, kp, kd, tau_ff; joint frame and order */
    const double *lower_rad, *upper_rad;  /* (n) the joints' limits (URDF), joint order */
    const int64_t *order;                 /* servo row k is joint order[k] */
    const double *row_frame, *row_offset; /* (5, n) joint -> servo factor; (n) the q offset */
    const double *lo64, *hi64;            /* (5, n) the servos' ranges */
    const float *lo32, *span32, *steps32; /* (5, n), (5, n), [5] */
    const uint64_t *torque_moves;         /* [4096] off the special frames */
    double *rows;                         /* out (5, n) servo frame, servo order */
    uint8_t *frames, *adjusted;           /* out (n, 8), (n) */
    int64_t not_finite;                   /* out: first field * n + row not finite, or -1 */
    int64_t n_adjusted;                   /* out */
    int64_t n_clamped;                    /* out: q targets beyond a joint limit, clamped to it */
    int64_t first_clamped;                /* out: the first such joint (joint order), or -1 */
} mh_commands;

static const int SHIFTS[5] = {48, 36, 24, 12, 0};
#define ALL_ONES_BUT_TORQUE ((UINT64_C(1) << 52) - 1)

/* A cycle's command rows from its joint targets (CanRobot._send): q, the velocity (none,
 * the row as it was sent, or the targets' rate since the last ones), the gains scaled,
 * no feed-forward torque — numpy's operations, element by element. */
typedef struct {
    int64_t n;
    const double *q_cmd;             /* (n) the targets, joint order */
    const double *last_q;            /* (n) the targets last sent */
    const double *kp_base, *kd_base; /* (n) the actuator table's gains */
    double *rows;                    /* (5, n) out: q, dq, kp, kd, tau_ff (mh_commands' joint_rows) */
    double period_s, kp_scale, kd_scale;
    int64_t velocity;                /* 0 none, 1 kept as sent, 2 (q - last) / period */
} mh_command_rows;

void mh_fill_command_rows(const mh_command_rows *c) {
    const int64_t n = c->n;
    double *q = c->rows, *dq = c->rows + n, *kp = c->rows + 2 * n, *kd = c->rows + 3 * n;
    double *tau = c->rows + 4 * n;
    for (int64_t i = 0; i < n; ++i) {
        q[i] = c->q_cmd[i];
        if (c->velocity == 0) dq[i] = 0.0;
        else if (c->velocity == 2) dq[i] = (q[i] - c->last_q[i]) / c->period_s;
        kp[i] = c->kp_base[i] * c->kp_scale;
        kd[i] = c->kd_base[i] * c->kd_scale;
        tau[i] = 0.0;
    }
}

/* Returns 0 and the frames, or -1 with nothing encoded when a value is not finite. */
int64_t mh_encode(mh_commands *c) {
    const int64_t n = c->n;
    c->not_finite = -1;
    c->n_adjusted = 0;
    c->n_clamped = 0;
    c->first_clamped = -1;
    for (int64_t f = 0; f < 5; ++f) {
        for (int64_t k = 0; k < n; ++k) {
            const int64_t j = c->order[k];
            double v = c->joint_rows[f * n + j];
            /* the last gate; a value not finite is left as it is, and refused below */
            if (f == 0 && isfinite(v) && (v < c->lower_rad[j] || v > c->upper_rad[j])) {
                v = v < c->lower_rad[j] ? c->lower_rad[j] : c->upper_rad[j];
                if (c->first_clamped < 0 || j < c->first_clamped) c->first_clamped = j;
                ++c->n_clamped;
            }
            v = v * c->row_frame[f * n + k];
            if (f == 0) v = v + c->row_offset[k];
            c->rows[f * n + k] = v;
            if (!isfinite(v) && c->not_finite < 0) c->not_finite = f * n + k;
        }
    }
    if (c->not_finite >= 0) return -1;
    for (int64_t k = 0; k < n; ++k) {
        uint64_t word = 0;
        for (int64_t f = 0; f < 5; ++f) {
            const int64_t at = f * n + k;
            word |= quantise(c->rows[at], c->lo64[at], c->hi64[at], c->lo32[at], c->steps32[f], c->span32[at])
                    << SHIFTS[f];
        }
        c->adjusted[k] = 0;
        if ((word >> 12) == ALL_ONES_BUT_TORQUE) {
            const uint64_t torque = word & 0xFFF, moved = c->torque_moves[torque];
            if (moved != torque) {
                word = (word & ~UINT64_C(0xFFF)) | moved;
                c->adjusted[k] = 1;
                ++c->n_adjusted;
            }
        }
        for (int b = 0; b < 8; ++b) c->frames[8 * k + b] = (uint8_t)(word >> (56 - 8 * b));
    }
    return 0;
}

/* the latest replies in joint terms (joint order) */
typedef struct {
    int64_t n;
    const int64_t *row_of_joint;
    const double *offset_rad, *direction;        /* joint order */
    const double *position, *velocity, *torque;  /* servo order, servo frame */
    double *q, *dq, *tau;                        /* out, joint order */
} mh_joints;

void mh_joint_state(const mh_joints *j) {
    for (int64_t i = 0; i < j->n; ++i) {
        const int64_t r = j->row_of_joint[i];
        j->q[i] = (j->position[r] - j->offset_rad[i]) * j->direction[i];
        j->dq[i] = j->velocity[r] * j->direction[i];
        j->tau[i] = j->torque[r] * j->direction[i];
    }
}

/* ---- the emulated servos' side (sim/servo_emulator.py): replies out, commands in ---- */

/* n servos' replies, Damiao layout (encode_replies). Returns 0, or -1 with nothing
 * written when a value is not finite or a state code is outside 0..15 (the caller then
 * lets the numpy encoder name it). */
typedef struct {
    int64_t n;
    const int64_t *nibble, *state;          /* (n) */
    const double *values;                   /* (5, n): p, v, t, T_mos, T_rotor */
    const double *lo64, *hi64;              /* (3, n) */
    const float *lo32, *span32, *steps32;   /* (3, n), (3, n), [3] */
    uint8_t *frames;                        /* out (n, 8) */
} mh_replies;

int64_t mh_encode_replies(const mh_replies *r) {
    const int64_t n = r->n;
    for (int64_t k = 0; k < 5 * n; ++k)
        if (!isfinite(r->values[k])) return -1;
    for (int64_t i = 0; i < n; ++i)
        if (r->state[i] < 0 || r->state[i] > 0xF) return -1;
    static const int shifts[3] = {40, 28, 16};
    for (int64_t i = 0; i < n; ++i) {
        uint64_t word = (uint64_t)((r->state[i] << 4) | (r->nibble[i] & 0xF)) << 56;
        for (int f = 0; f < 3; ++f) {
            const int64_t at = f * n + i;
            word |= quantise(r->values[at], r->lo64[at], r->hi64[at], r->lo32[at], r->steps32[f], r->span32[at])
                    << shifts[f];
        }
        for (int f = 3; f < 5; ++f) { /* temperatures: rounded half to even, 0..255 degC */
            double t = nearbyint(r->values[f * n + i]);
            t = t < 0.0 ? 0.0 : (t > 255.0 ? 255.0 : t);
            word |= (uint64_t)t << (f == 3 ? 8 : 0);
        }
        for (int b = 0; b < 8; ++b) r->frames[8 * i + b] = (uint8_t)(word >> (56 - 8 * b));
    }
    return 0;
}

/* What n servos make of command frames (decode_command_fields): (5, n) p, v, kp, kd, t. */
typedef struct {
    int64_t n;
    const uint8_t *raw;                    /* (n, 8) */
    const float *lo32, *span32, *steps32;  /* (5, n), (5, n), [5] */
    double *values;                        /* out (5, n) */
} mh_command_fields;

void mh_decode_commands(const mh_command_fields *c) {
    static const int shifts[5] = {48, 36, 24, 12, 0};
    static const uint64_t masks[5] = {0xFFFF, 0xFFF, 0xFFF, 0xFFF, 0xFFF};
    for (int64_t i = 0; i < c->n; ++i) {
        const uint64_t word = word_of(c->raw + 8 * i);
        for (int f = 0; f < 5; ++f) {
            const int64_t at = f * c->n + i;
            c->values[at] = dequantise((word >> shifts[f]) & masks[f], c->lo32[at], c->span32[at], c->steps32[f]);
        }
    }
}

/* ---- the layouts the ctypes mirrors in servo_pass.py are checked against at load ---- */

#define MH_SERVO_BLOCK_FIELDS(X) \
    X(mh_servo_block, n) X(mh_servo_block, id_nibble) X(mh_servo_block, p_low) \
    X(mh_servo_block, p_high) X(mh_servo_block, known_state) X(mh_servo_block, error_state) \
    X(mh_servo_block, reply_lo) X(mh_servo_block, reply_span) X(mh_servo_block, reply_steps) \
    X(mh_servo_block, raw) X(mh_servo_block, awaiting) X(mh_servo_block, fresh) \
    X(mh_servo_block, late_taken) X(mh_servo_block, expect_enabled) X(mh_servo_block, faulted) \
    X(mh_servo_block, silent) X(mh_servo_block, ever_replied) X(mh_servo_block, position_rad) \
    X(mh_servo_block, velocity_rad_s) X(mh_servo_block, torque_nm) \
    X(mh_servo_block, temperature_c) X(mh_servo_block, state) X(mh_servo_block, unanswered) \
    X(mh_servo_block, missing) X(mh_servo_block, unanswered_since_s) X(mh_servo_block, rejected) \
    X(mh_servo_block, new_fault) X(mh_servo_block, alone) X(mh_servo_block, bus_of) \
    X(mh_servo_block, heard) X(mh_servo_block, late_pending)
MH_LAYOUT(mh_servo_block, MH_SERVO_BLOCK_FIELDS)

#define MH_COMMANDS_FIELDS(X) \
    X(mh_commands, n) X(mh_commands, joint_rows) X(mh_commands, lower_rad) \
    X(mh_commands, upper_rad) X(mh_commands, order) X(mh_commands, row_frame) \
    X(mh_commands, row_offset) X(mh_commands, lo64) X(mh_commands, hi64) X(mh_commands, lo32) \
    X(mh_commands, span32) X(mh_commands, steps32) X(mh_commands, torque_moves) \
    X(mh_commands, rows) X(mh_commands, frames) X(mh_commands, adjusted) \
    X(mh_commands, not_finite) X(mh_commands, n_adjusted) X(mh_commands, n_clamped) \
    X(mh_commands, first_clamped)
MH_LAYOUT(mh_commands, MH_COMMANDS_FIELDS)

#define MH_JOINTS_FIELDS(X) \
    X(mh_joints, n) X(mh_joints, row_of_joint) X(mh_joints, offset_rad) X(mh_joints, direction) \
    X(mh_joints, position) X(mh_joints, velocity) X(mh_joints, torque) X(mh_joints, q) \
    X(mh_joints, dq) X(mh_joints, tau)
MH_LAYOUT(mh_joints, MH_JOINTS_FIELDS)

#define MH_COMMAND_ROWS_FIELDS(X) \
    X(mh_command_rows, n) X(mh_command_rows, q_cmd) X(mh_command_rows, last_q) \
    X(mh_command_rows, kp_base) X(mh_command_rows, kd_base) X(mh_command_rows, rows) \
    X(mh_command_rows, period_s) X(mh_command_rows, kp_scale) X(mh_command_rows, kd_scale) \
    X(mh_command_rows, velocity)
MH_LAYOUT(mh_command_rows, MH_COMMAND_ROWS_FIELDS)

#define MH_REPLIES_FIELDS(X) \
    X(mh_replies, n) X(mh_replies, nibble) X(mh_replies, state) X(mh_replies, values) \
    X(mh_replies, lo64) X(mh_replies, hi64) X(mh_replies, lo32) X(mh_replies, span32) \
    X(mh_replies, steps32) X(mh_replies, frames)
MH_LAYOUT(mh_replies, MH_REPLIES_FIELDS)

#define MH_COMMAND_FIELDS_FIELDS(X) \
    X(mh_command_fields, n) X(mh_command_fields, raw) X(mh_command_fields, lo32) \
    X(mh_command_fields, span32) X(mh_command_fields, steps32) X(mh_command_fields, values)
MH_LAYOUT(mh_command_fields, MH_COMMAND_FIELDS_FIELDS)
