/*
 * One firmware loop iteration: watchdog, input, servo slew and parking, telemetry
 * (serial_protocol.md section 7, "Firmware control loop", and the stall rule).
 */
#include "fw_internal.h"

#define N GLFW_NUM_JOINTS

static float step_towards(float from, float to, float max_step)
{
    float d = to - from;
    if (d > max_step) {
        d = max_step;
    } else if (d < -max_step) {
        d = -max_step;
    }
    return from + d;
}

/* The watchdog "as it would have fired": HOLD starts hold_timeout after the last target, so
 * after a stall longer than hold + limp the firmware goes straight to LIMP. */
static void run_watchdog(glfw_fw *fw, uint32_t now)
{
    uint32_t hold_us = (uint32_t)fw->hold_ms * 1000u;
    if (fw->state == GLFW_STATE_ARMED && now - fw->last_target_us > hold_us) {
        fw->state = GLFW_STATE_HOLD;
        fw->hold_started_us = fw->last_target_us + hold_us;
        fw->events |= GLFW_FAULT_WATCHDOG;
    }
    if (fw->state == GLFW_STATE_HOLD && now - fw->hold_started_us > (uint32_t)fw->limp_ms * 1000u) {
        fw->state = GLFW_STATE_LIMP;
        fw->events |= GLFW_FAULT_WATCHDOG;
        glfw__start_parking(fw, now);
    }
}

/* After a stall: what waited in the receive buffer is stale (targets queued up to seconds
 * ago), so it is dropped unread, uncounted, and decoding restarts at the next delimiter. */
static void discard_input(glfw_fw *fw)
{
    uint8_t scratch[64];
    uint32_t total = 0;
    size_t n;
    if (fw->hal->serial_discard != NULL) {
        fw->hal->serial_discard(fw->hal->ctx);
    }
    while (total < GLFW_DISCARD_MAX &&
           (n = fw->hal->serial_read(fw->hal->ctx, scratch, sizeof scratch)) > 0) {
        total += (uint32_t)n;
    }
    fw->stats.bytes_discarded += total;
    glfw_decoder_resync(&fw->decoder);
}

static void read_input(glfw_fw *fw, uint32_t now)
{
    uint8_t buf[64];
    uint32_t total = 0;
    size_t n;
    glfw_rx_frame rx;
    while (total < GLFW_RX_BUDGET && (n = fw->hal->serial_read(fw->hal->ctx, buf, sizeof buf)) > 0) {
        total += (uint32_t)n;
        for (size_t i = 0; i < n; i++) {
            if (glfw_decoder_push(&fw->decoder, buf[i], &rx)) {
                glfw__handle(fw, &rx, now);
            }
        }
    }
}

static void read_servos(glfw_fw *fw, uint8_t missing[N])
{
    const glfw_hal *hal = fw->hal;
    float measured[N];
    for (int i = 0; i < N; i++) {
        missing[i] = 0;
    }
    if (hal->servo_read == NULL) {
        return;
    }
    if (!hal->servo_read(hal->ctx, measured)) {
        glfw_set_condition(fw, GLFW_FAULT_SERVO_ERROR, 1);
        return;
    }
    glfw_set_condition(fw, GLFW_FAULT_SERVO_ERROR, 0);
    for (int i = 0; i < N; i++) {
        if (measured[i] == measured[i]) {
            fw->q[i] = measured[i];
        } else {
            missing[i] = 1; /* keeps its last value inside; reported as not available */
        }
    }
}

static void control(glfw_fw *fw, uint32_t now, uint32_t dt_us)
{
    float dt = (float)(dt_us < GLFW_MAX_CONTROL_DT_US ? dt_us : GLFW_MAX_CONTROL_DT_US) * 1e-6f;
    if (fw->state == GLFW_STATE_ARMED || fw->state == GLFW_STATE_HOLD) {
        for (int i = 0; i < N; i++) {
            fw->setpoint[i] = step_towards(fw->setpoint[i], fw->target[i], fw->max_speed[i] * dt);
        }
    } else if (fw->parking) {
        int done = 1;
        for (int i = 0; i < N; i++) {
            float off = fw->rest[i] - fw->q[i];
            done &= off < GLFW_PARK_TOLERANCE && off > -GLFW_PARK_TOLERANCE;
            fw->setpoint[i] = step_towards(fw->setpoint[i], fw->rest[i], fw->park_speed * dt);
        }
        if (done || now - fw->park_started_us > (uint32_t)fw->park_timeout_ms * 1000u) {
            glfw__torque_off(fw);
        }
    }
    fw->hal->servo_write(fw->hal->ctx, fw->setpoint, fw->torque);
    if (fw->hal->servo_read == NULL) {
        for (int i = 0; i < N; i++) {
            fw->q[i] = fw->setpoint[i]; /* estimated: the servo is where it was told to be */
        }
    } else if (!fw->torque) {
        for (int i = 0; i < N; i++) {
            fw->setpoint[i] = fw->q[i]; /* an unpowered servo's setpoint follows its shaft */
        }
    }
}

static void send_telemetry(glfw_fw *fw, uint32_t now, const uint8_t missing[N])
{
    const glfw_hal *hal = fw->hal;
    glfw_message m;
    glfw_telemetry *t = &m.u.telemetry;
    uint8_t flags = 0;
    m.type = GLFW_TELEMETRY;
    t->battery_mv = 0;
    if (hal->battery_read != NULL && hal->battery_read(hal->ctx, &t->battery_mv)) {
        flags |= GLFW_FLAG_BATTERY_VALID;
        glfw_set_condition(fw, GLFW_FAULT_LOW_BATTERY, t->battery_mv < fw->board.low_battery_mv);
    } else {
        t->battery_mv = 0;
    }
    /* No IMU (or a failing one): identity, zero rate, zero acceleration, IMU_VALID clear. */
    glfw_imu imu = {{1.0f, 0.0f, 0.0f, 0.0f}, {0.0f, 0.0f, 0.0f}, {0.0f, 0.0f, 0.0f}};
    if (hal->imu_read != NULL) {
        glfw_imu sample;
        int ok = hal->imu_read(hal->ctx, &sample);
        glfw_set_condition(fw, GLFW_FAULT_IMU_ERROR, !ok);
        if (ok) {
            imu = sample;
            flags |= GLFW_FLAG_IMU_VALID;
        }
    }
    for (int i = 0; i < 4; i++) {
        t->imu_quat[i] = glfw__scale(imu.quat_wxyz[i], 1.0f / 16384.0f);
    }
    for (int i = 0; i < 3; i++) {
        t->imu_gyro[i] = glfw__scale(imu.gyro_rad_s[i], 1e-3f);
        t->imu_accel[i] = glfw__scale(imu.accel_m_s2[i], 2e-3f);
    }
    if (fw->torque) {
        flags |= GLFW_FLAG_TORQUE_ON;
    }
    if (fw->limits_set) {
        flags |= GLFW_FLAG_LIMITS_SET;
    }
    if (fw->rest_set) {
        flags |= GLFW_FLAG_REST_SET;
    }
    if (hal->servo_read == NULL) {
        flags |= GLFW_FLAG_Q_ESTIMATED;
    }
    for (int i = 0; i < N; i++) {
        t->q[i] = missing[i] ? (int16_t)GLFW_ANGLE_NOT_AVAILABLE : glfw_angle_to_counts(fw->q[i]);
    }
    t->state = fw->state;
    t->flags = flags;
    t->faults = (uint16_t)(fw->conditions | fw->events);
    fw->events = 0; /* events are reported once */
    t->last_target_seq = fw->last_target_seq;
    t->mcu_time_us = now;
    t->rx_errors = (uint16_t)(fw->stats.rx_errors & 0xFFFFu);
    glfw__send(fw, &m);
}

void glfw_step(glfw_fw *fw)
{
    uint32_t now = fw->hal->micros(fw->hal->ctx);
    uint32_t dt_us = fw->loop_started ? now - fw->last_loop_us : 0;
    int stalled = fw->loop_started && dt_us > (uint32_t)fw->hold_ms * 1000u;
    fw->loop_started = 1;
    fw->last_loop_us = now;
    /* The watchdog first, before any input: a stalled loop holds instead of applying the
     * targets that queued up meanwhile. */
    run_watchdog(fw, now);
    if (stalled) {
        fw->stats.stalls++;
        discard_input(fw);
    }
    read_input(fw, now);
    uint8_t missing[N];
    read_servos(fw, missing);
    control(fw, now, dt_us);
    if (!fw->handshake_ok) {
        fw->next_telemetry_us = now; /* the first telemetry goes out right after the HELLO */
        return;
    }
    if ((int32_t)(now - fw->next_telemetry_us) >= 0) {
        send_telemetry(fw, now, missing);
        fw->next_telemetry_us += fw->telemetry_period_us;
        if ((int32_t)(now - fw->next_telemetry_us) > 0) {
            fw->next_telemetry_us = now; /* fell behind: do not send a burst */
        }
    }
}
