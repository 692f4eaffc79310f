/*
 * The firmware state machine: boot, the handshake, commands and TARGETS (serial_protocol.md
 * sections 3, 5 and 7, with the decisions of issue 13 section 3).
 *
 * Who answers what: HELLO -> HELLO_REPLY always; HEARTBEAT -> HEARTBEAT_REPLY after a
 * successful handshake only; TARGETS -> nothing; every other host message -> ACK. A rejected
 * frame with a good CRC gets an ACK with its code, unless it is a HELLO, HEARTBEAT or TARGETS.
 */
#include "fw_internal.h"

#define N GLFW_NUM_JOINTS

static float clampf(float v, float lo, float hi) { return v < lo ? lo : (v > hi ? hi : v); }

static float absf(float v) { return v < 0.0f ? -v : v; }

void glfw_init(glfw_fw *fw, const glfw_hal *hal, const glfw_board *board)
{
    uint8_t *bytes = (uint8_t *)fw; /* all-zero: 0, 0.0f and NULL on every supported target */
    for (size_t i = 0; i < sizeof *fw; i++) {
        bytes[i] = 0;
    }
    fw->hal = hal;
    fw->board = *board;
    if (fw->board.default_telemetry_rate_hz < 1 || fw->board.default_telemetry_rate_hz > 1000) {
        fw->board.default_telemetry_rate_hz = 100;
    }
    fw->state = GLFW_STATE_BOOT;
    fw->hold_ms = 100;
    fw->limp_ms = 1000;
    fw->park_speed = 0.5f;
    fw->park_timeout_ms = 3000;
    fw->telemetry_period_us = 1000000u / fw->board.default_telemetry_rate_hz;
    for (int i = 0; i < N; i++) {
        fw->lower[i] = -32767;
        fw->upper[i] = 32767;
        fw->max_speed[i] = 1.0f;
        fw->q[i] = board->boot_q_rad[i];
    }
    float measured[N];
    if (hal->servo_read != NULL && hal->servo_read(hal->ctx, measured)) {
        for (int i = 0; i < N; i++) {
            if (measured[i] == measured[i]) {
                fw->q[i] = measured[i];
            }
        }
    }
    for (int i = 0; i < N; i++) {
        fw->setpoint[i] = fw->q[i];
        fw->target[i] = fw->q[i];
    }
    fw->imu.quat_wxyz[0] = 1.0f;
    glfw_decoder_init(&fw->decoder);
    hal->servo_write(hal->ctx, fw->setpoint, 0);
    fw->state = GLFW_STATE_IDLE; /* servos initialised, positions read */
}

uint8_t glfw_get_state(const glfw_fw *fw) { return fw->state; }

int glfw_torque_on(const glfw_fw *fw) { return fw->torque; }

int glfw_first_target_since_arm(const glfw_fw *fw, uint32_t *at_us)
{
    if (!fw->first_target_seen) {
        return 0;
    }
    *at_us = fw->first_target_us;
    return 1;
}

uint8_t glfw_capabilities(const glfw_fw *fw)
{
    uint8_t caps = 0;
    if (fw->hal->imu_read != NULL) {
        caps |= GLFW_CAP_IMU;
    }
    if (fw->hal->battery_read != NULL) {
        caps |= GLFW_CAP_BATTERY;
    }
    if (fw->hal->servo_read != NULL) {
        caps |= GLFW_CAP_POSITION_FEEDBACK;
    }
    return caps;
}

void glfw__send(glfw_fw *fw, glfw_message *m)
{
    uint8_t frame[GLFW_MAX_FRAME];
    m->seq = fw->tx_seq++;
    size_t n = glfw_encode_frame(m, frame, sizeof frame);
    fw->hal->serial_write(fw->hal->ctx, frame, n);
    fw->stats.frames_sent++;
}

static void send_ack(glfw_fw *fw, uint8_t type, uint16_t seq, uint8_t code)
{
    glfw_message m;
    m.type = GLFW_ACK;
    m.u.ack.acked_type = type;
    m.u.ack.acked_seq = seq;
    m.u.ack.code = code;
    glfw__send(fw, &m);
}

void glfw__torque_off(glfw_fw *fw)
{
    fw->torque = 0;
    fw->parking = 0;
}

void glfw__start_parking(glfw_fw *fw, uint32_t now)
{
    if (fw->torque && fw->rest_set && fw->park_speed > 0.0f) {
        fw->parking = 1;
        fw->park_started_us = now;
    } else {
        glfw__torque_off(fw);
    }
}

static void disarm(glfw_fw *fw, uint32_t now)
{
    fw->state = GLFW_STATE_IDLE;
    glfw__start_parking(fw, now);
}

void glfw_set_condition(glfw_fw *fw, uint16_t bits, int active)
{
    if (!active) {
        fw->conditions = (uint16_t)(fw->conditions & ~bits);
        return;
    }
    fw->conditions |= bits;
    if ((bits & GLFW_FAULT_STATE_CAUSES) && fw->state != GLFW_STATE_ESTOP) {
        glfw__torque_off(fw);
        fw->state = GLFW_STATE_FAULT;
    }
}

static void on_hello(glfw_fw *fw, const glfw_message *m, uint32_t now)
{
    int ok = m->u.hello.version == GLFW_PROTOCOL_VERSION && m->u.hello.joint_count == N;
    if (fw->state == GLFW_STATE_ARMED || fw->state == GLFW_STATE_HOLD) {
        disarm(fw, now); /* a new host session never inherits an armed robot */
    }
    fw->handshake_ok = (uint8_t)ok;
    fw->has_last_target_seq = 0; /* the host restarts its seq: the next TARGETS applies */
    glfw_message r;
    r.type = GLFW_HELLO_REPLY;
    r.u.hello_reply.version = GLFW_PROTOCOL_VERSION;
    r.u.hello_reply.joint_count = N;
    r.u.hello_reply.capabilities = glfw_capabilities(fw);
    r.u.hello_reply.firmware_major = GLFW_FIRMWARE_MAJOR;
    r.u.hello_reply.firmware_minor = GLFW_FIRMWARE_MINOR;
    r.u.hello_reply.state = fw->state; /* after handling the HELLO */
    glfw__send(fw, &r);
}

static void on_targets(glfw_fw *fw, const glfw_message *m, uint32_t now)
{
    if (!fw->handshake_ok || (fw->state != GLFW_STATE_ARMED && fw->state != GLFW_STATE_HOLD)) {
        fw->stats.targets_ignored++;
        return;
    }
    if (fw->has_last_target_seq) {
        uint16_t d = (uint16_t)(m->seq - fw->last_target_seq);
        if (d == 0) {
            fw->stats.targets_duplicate++;
            return;
        }
        if (d >= 0x8000u) {
            fw->stats.targets_late++;
            return;
        }
    }
    float dt = (float)(now - fw->last_target_us) * 1e-6f;
    if (dt < GLFW_MIN_TARGET_DT) {
        dt = GLFW_MIN_TARGET_DT;
    }
    for (int i = 0; i < N; i++) {
        int16_t c = m->u.targets.q[i];
        if (c < fw->lower[i] || c > fw->upper[i]) {
            c = c < fw->lower[i] ? fw->lower[i] : fw->upper[i];
            fw->events |= GLFW_FAULT_TARGET_CLAMPED;
        }
        float q = glfw_counts_to_angle(c);
        /* Against the previous applied (clamped) target, or the pose seeded by ARM. */
        if (absf(q - fw->target[i]) > GLFW_SPEED_CHECK_SLACK * fw->max_speed[i] * dt) {
            fw->events |= GLFW_FAULT_SPEED_LIMITED;
        }
        fw->target[i] = q;
    }
    fw->last_target_us = now;
    fw->last_target_seq = m->seq;
    fw->has_last_target_seq = 1;
    fw->stats.targets_applied++;
    if (!fw->first_target_seen) {
        fw->first_target_seen = 1;
        fw->first_target_us = now;
    }
    if (fw->state == GLFW_STATE_HOLD) {
        fw->state = GLFW_STATE_ARMED;
    }
}

static uint8_t arm(glfw_fw *fw, uint32_t now)
{
    if (fw->state == GLFW_STATE_ESTOP) {
        return GLFW_ESTOP_LATCHED;
    }
    if (fw->state == GLFW_STATE_FAULT || (fw->conditions & GLFW_FAULT_STATE_CAUSES)) {
        return GLFW_FAULT_ACTIVE;
    }
    if (!fw->limits_set) {
        return GLFW_NOT_CONFIGURED;
    }
    if (fw->state == GLFW_STATE_ARMED || fw->state == GLFW_STATE_HOLD) {
        return GLFW_OK; /* a retransmitted ARM is harmless */
    }
    for (int i = 0; i < N; i++) { /* start from the measured pose: nothing jumps */
        float seed = clampf(fw->q[i], glfw_counts_to_angle(fw->lower[i]),
                            glfw_counts_to_angle(fw->upper[i]));
        fw->setpoint[i] = seed;
        fw->target[i] = seed;
    }
    fw->last_target_us = now;
    fw->has_last_target_seq = 0;
    fw->first_target_seen = 0;
    fw->parking = 0;
    fw->torque = 1;
    fw->state = GLFW_STATE_ARMED;
    return GLFW_OK;
}

static uint8_t configure(glfw_fw *fw, const glfw_configure *c)
{
    if (c->hold_timeout_ms < 10 || c->hold_timeout_ms > 1000 || c->limp_timeout_ms > 10000 ||
        c->telemetry_rate_hz < 1 || c->telemetry_rate_hz > 1000 || c->park_timeout_ms < 100 ||
        c->park_timeout_ms > 60000) {
        return GLFW_INVALID_VALUE;
    }
    fw->hold_ms = c->hold_timeout_ms;
    fw->limp_ms = c->limp_timeout_ms;
    fw->telemetry_period_us = 1000000u / c->telemetry_rate_hz;
    fw->park_speed = (float)c->park_speed_mrad_s * 1e-3f;
    fw->park_timeout_ms = c->park_timeout_ms;
    return GLFW_OK;
}

static int driving(const glfw_fw *fw)
{
    return fw->state == GLFW_STATE_ARMED || fw->state == GLFW_STATE_HOLD;
}

/* Limits changed while driving must clamp nothing (serial_protocol.md section 5.6): the
 * current target and setpoint, so the whole slew between them, stay within the new limits,
 * give or take half a count (the float rounding of the slew). */
static int holds_within(const glfw_fw *fw, const glfw_set_limits *l)
{
    const float tol = 0.5f * GLFW_ANGLE_LSB;
    for (int i = 0; i < N; i++) {
        float lo = glfw_counts_to_angle(l->lower[i]) - tol;
        float hi = glfw_counts_to_angle(l->upper[i]) + tol;
        if (fw->target[i] < lo || fw->target[i] > hi || fw->setpoint[i] < lo ||
            fw->setpoint[i] > hi) {
            return 0;
        }
    }
    return 1;
}

static uint8_t set_limits(glfw_fw *fw, const glfw_set_limits *l)
{
    for (int i = 0; i < N; i++) {
        if (l->lower[i] >= l->upper[i] || l->max_speed[i] == 0) {
            return GLFW_INVALID_VALUE;
        }
    }
    if (driving(fw) && !holds_within(fw, l)) {
        return GLFW_BAD_STATE; /* the held pose would be clamped: a jump */
    }
    for (int i = 0; i < N; i++) {
        fw->lower[i] = l->lower[i];
        fw->upper[i] = l->upper[i];
        fw->max_speed[i] = (float)l->max_speed[i] * 1e-3f;
    }
    fw->limits_set = 1;
    return GLFW_OK;
}

static uint8_t set_rest(glfw_fw *fw, const glfw_angles *rest)
{
    if (fw->limits_set) {
        for (int i = 0; i < N; i++) {
            if (rest->q[i] < fw->lower[i] || rest->q[i] > fw->upper[i]) {
                return GLFW_INVALID_VALUE;
            }
        }
    }
    for (int i = 0; i < N; i++) {
        fw->rest[i] = glfw_counts_to_angle(rest->q[i]);
    }
    fw->rest_set = 1;
    return GLFW_OK;
}

static uint8_t command(glfw_fw *fw, const glfw_message *m, uint32_t now)
{
    uint8_t state = fw->state;
    switch (m->type) {
    case GLFW_ESTOP: /* from every state, also before the handshake; no parking */
        glfw__torque_off(fw);
        fw->state = GLFW_STATE_ESTOP;
        return GLFW_OK;
    case GLFW_CLEAR:
        if (state == GLFW_STATE_ESTOP) {
            fw->state = GLFW_STATE_IDLE;
        } else if (state == GLFW_STATE_FAULT) {
            if (fw->conditions & GLFW_FAULT_STATE_CAUSES) {
                return GLFW_FAULT_ACTIVE;
            }
            fw->state = GLFW_STATE_IDLE;
        }
        return GLFW_OK;
    case GLFW_ARM: return arm(fw, now);
    case GLFW_DISARM:
        if (state == GLFW_STATE_ESTOP) {
            return GLFW_ESTOP_LATCHED;
        }
        if (state == GLFW_STATE_ARMED || state == GLFW_STATE_HOLD || state == GLFW_STATE_LIMP) {
            disarm(fw, now);
        }
        return GLFW_OK;
    default: break;
    }
    switch (m->type) {
    case GLFW_CONFIGURE:
        if (driving(fw)) {
            return GLFW_BAD_STATE; /* no reconfiguration while driving */
        }
        return configure(fw, &m->u.configure);
    /* Calibration while holding a pose (section 5.6): limits that clamp nothing, any rest pose
     * within the limits (used only when parking). */
    case GLFW_SET_LIMITS: return set_limits(fw, &m->u.limits);
    case GLFW_SET_REST: return set_rest(fw, &m->u.rest);
    default: return GLFW_UNKNOWN_TYPE;
    }
}

static uint8_t reject_code(enum glfw_reject reject)
{
    switch (reject) {
    case GLFW_REJECT_UNKNOWN_TYPE: return GLFW_UNKNOWN_TYPE;
    case GLFW_REJECT_BAD_LENGTH: return GLFW_BAD_LENGTH;
    default: return GLFW_INVALID_VALUE;
    }
}

void glfw__handle(glfw_fw *fw, const glfw_rx_frame *rx, uint32_t now)
{
    const glfw_message *m = &rx->msg;
    if (rx->reject != GLFW_REJECT_NONE) {
        fw->stats.rx_errors++;
        fw->stats.rejects[rx->reject]++;
        fw->events |= GLFW_FAULT_RX_ERROR;
        if (rx->has_header && m->type != GLFW_HELLO && m->type != GLFW_HEARTBEAT &&
            m->type != GLFW_TARGETS) {
            send_ack(fw, m->type, m->seq, reject_code(rx->reject));
        }
        return;
    }
    fw->stats.rx_frames++;
    switch (m->type) {
    case GLFW_HELLO: on_hello(fw, m, now); return;
    case GLFW_HEARTBEAT:
        if (fw->handshake_ok) {
            glfw_message r;
            r.type = GLFW_HEARTBEAT_REPLY;
            r.u.heartbeat_reply.host_time_us = m->u.heartbeat.host_time_us;
            r.u.heartbeat_reply.mcu_time_us = now;
            glfw__send(fw, &r);
        }
        return;
    case GLFW_TARGETS: on_targets(fw, m, now); return;
    case GLFW_ARM:
    case GLFW_DISARM:
    case GLFW_ESTOP:
    case GLFW_CLEAR:
    case GLFW_CONFIGURE:
    case GLFW_SET_LIMITS:
    case GLFW_SET_REST: {
        uint8_t code = (fw->handshake_ok || m->type == GLFW_ESTOP) ? command(fw, m, now)
                                                                   : (uint8_t)GLFW_NO_HANDSHAKE;
        send_ack(fw, m->type, m->seq, code);
        return;
    }
    default: return; /* a frame of the other direction: ignored */
    }
}
