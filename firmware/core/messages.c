/*
 * Messages: payload layouts of serial_protocol.md section 5, little-endian with explicit sizes
 * (never a struct copied onto the wire: padding and byte order differ between boards), and the
 * angle scaling (2e-4 rad per count, round half away from zero).
 */
#include "fw_internal.h"

#define N GLFW_NUM_JOINTS

int glfw_payload_size(uint8_t type)
{
    switch (type) {
    case GLFW_HELLO: return 3;
    case GLFW_HEARTBEAT: return 4;
    case GLFW_TARGETS: return 2 * N;
    case GLFW_ARM:
    case GLFW_DISARM:
    case GLFW_ESTOP:
    case GLFW_CLEAR: return 0;
    case GLFW_CONFIGURE: return 10;
    case GLFW_SET_LIMITS: return 6 * N;
    case GLFW_SET_REST: return 2 * N;
    case GLFW_HELLO_REPLY: return 7;
    case GLFW_HEARTBEAT_REPLY: return 8;
    case GLFW_TELEMETRY: return 14 + 2 * N + 20;
    case GLFW_ACK: return 4;
    default: return -1;
    }
}

/* ---------------------------------------------------------------- little-endian writer */

typedef struct {
    uint8_t *p;
    size_t n;
} writer;

static void put_u8(writer *w, uint8_t v) { w->p[w->n++] = v; }

static void put_u16(writer *w, uint16_t v)
{
    w->p[w->n++] = (uint8_t)(v & 0xFFu);
    w->p[w->n++] = (uint8_t)(v >> 8);
}

static void put_u32(writer *w, uint32_t v)
{
    put_u16(w, (uint16_t)(v & 0xFFFFu));
    put_u16(w, (uint16_t)(v >> 16));
}

static void put_i16s(writer *w, const int16_t *v, int count)
{
    for (int i = 0; i < count; i++) {
        put_u16(w, (uint16_t)v[i]);
    }
}

static void put_u16s(writer *w, const uint16_t *v, int count)
{
    for (int i = 0; i < count; i++) {
        put_u16(w, v[i]);
    }
}

size_t glfw_pack_payload(const glfw_message *m, uint8_t *out)
{
    writer w = {out, 0};
    switch (m->type) {
    case GLFW_HELLO:
        put_u16(&w, m->u.hello.version);
        put_u8(&w, m->u.hello.joint_count);
        break;
    case GLFW_HEARTBEAT: put_u32(&w, m->u.heartbeat.host_time_us); break;
    case GLFW_TARGETS: put_i16s(&w, m->u.targets.q, N); break;
    case GLFW_SET_REST: put_i16s(&w, m->u.rest.q, N); break;
    case GLFW_CONFIGURE:
        put_u16(&w, m->u.configure.hold_timeout_ms);
        put_u16(&w, m->u.configure.limp_timeout_ms);
        put_u16(&w, m->u.configure.telemetry_rate_hz);
        put_u16(&w, m->u.configure.park_speed_mrad_s);
        put_u16(&w, m->u.configure.park_timeout_ms);
        break;
    case GLFW_SET_LIMITS:
        put_i16s(&w, m->u.limits.lower, N);
        put_i16s(&w, m->u.limits.upper, N);
        put_u16s(&w, m->u.limits.max_speed, N);
        break;
    case GLFW_HELLO_REPLY:
        put_u16(&w, m->u.hello_reply.version);
        put_u8(&w, m->u.hello_reply.joint_count);
        put_u8(&w, m->u.hello_reply.capabilities);
        put_u8(&w, m->u.hello_reply.firmware_major);
        put_u8(&w, m->u.hello_reply.firmware_minor);
        put_u8(&w, m->u.hello_reply.state);
        break;
    case GLFW_HEARTBEAT_REPLY:
        put_u32(&w, m->u.heartbeat_reply.host_time_us);
        put_u32(&w, m->u.heartbeat_reply.mcu_time_us);
        break;
    case GLFW_TELEMETRY: {
        const glfw_telemetry *t = &m->u.telemetry;
        put_u8(&w, t->state);
        put_u8(&w, t->flags);
        put_u16(&w, t->faults);
        put_u16(&w, t->last_target_seq);
        put_u32(&w, t->mcu_time_us);
        put_u16(&w, t->battery_mv);
        put_u16(&w, t->rx_errors);
        put_i16s(&w, t->q, N);
        put_i16s(&w, t->imu_quat, 4);
        put_i16s(&w, t->imu_gyro, 3);
        put_i16s(&w, t->imu_accel, 3);
        break;
    }
    case GLFW_ACK:
        put_u8(&w, m->u.ack.acked_type);
        put_u16(&w, m->u.ack.acked_seq);
        put_u8(&w, m->u.ack.code);
        break;
    default: break; /* ARM, DISARM, ESTOP, CLEAR: no payload */
    }
    return w.n;
}

/* ---------------------------------------------------------------- little-endian reader */

typedef struct {
    const uint8_t *p;
    size_t n;
} reader;

static uint8_t get_u8(reader *r) { return r->p[r->n++]; }

static uint16_t get_u16(reader *r)
{
    uint16_t v = (uint16_t)(r->p[r->n] | (r->p[r->n + 1] << 8));
    r->n += 2;
    return v;
}

static uint32_t get_u32(reader *r)
{
    uint32_t lo = get_u16(r);
    return lo | ((uint32_t)get_u16(r) << 16);
}

/* Two's complement without implementation-defined conversion of out-of-range values. */
static int16_t as_i16(uint16_t v)
{
    return (v & 0x8000u) ? (int16_t)(-(int32_t)(0x10000u - v)) : (int16_t)v;
}

/* Reads count angles; 1 if one of them is -32768 (no valid target, rest pose or limit). */
static int get_angles(reader *r, int16_t *v, int count)
{
    int undefined = 0;
    for (int i = 0; i < count; i++) {
        v[i] = as_i16(get_u16(r));
        undefined |= v[i] == GLFW_ANGLE_NOT_AVAILABLE;
    }
    return undefined;
}

static void get_i16s(reader *r, int16_t *v, int count)
{
    for (int i = 0; i < count; i++) {
        v[i] = as_i16(get_u16(r));
    }
}

enum glfw_reject glfw_unpack_payload(uint8_t type, const uint8_t *payload, size_t n,
                                     glfw_message *m)
{
    int size = glfw_payload_size(type);
    if (size < 0) {
        return GLFW_REJECT_UNKNOWN_TYPE;
    }
    if ((size_t)size != n) {
        return GLFW_REJECT_BAD_LENGTH;
    }
    reader r = {payload, 0};
    int undefined = 0;
    m->type = type;
    switch (type) {
    case GLFW_HELLO:
        m->u.hello.version = get_u16(&r);
        m->u.hello.joint_count = get_u8(&r);
        break;
    case GLFW_HEARTBEAT: m->u.heartbeat.host_time_us = get_u32(&r); break;
    case GLFW_TARGETS: undefined = get_angles(&r, m->u.targets.q, N); break;
    case GLFW_SET_REST: undefined = get_angles(&r, m->u.rest.q, N); break;
    case GLFW_CONFIGURE:
        m->u.configure.hold_timeout_ms = get_u16(&r);
        m->u.configure.limp_timeout_ms = get_u16(&r);
        m->u.configure.telemetry_rate_hz = get_u16(&r);
        m->u.configure.park_speed_mrad_s = get_u16(&r);
        m->u.configure.park_timeout_ms = get_u16(&r);
        break;
    case GLFW_SET_LIMITS:
        undefined = get_angles(&r, m->u.limits.lower, N);
        undefined |= get_angles(&r, m->u.limits.upper, N);
        for (int i = 0; i < N; i++) {
            m->u.limits.max_speed[i] = get_u16(&r);
        }
        break;
    case GLFW_HELLO_REPLY:
        m->u.hello_reply.version = get_u16(&r);
        m->u.hello_reply.joint_count = get_u8(&r);
        m->u.hello_reply.capabilities = get_u8(&r);
        m->u.hello_reply.firmware_major = get_u8(&r);
        m->u.hello_reply.firmware_minor = get_u8(&r);
        m->u.hello_reply.state = get_u8(&r);
        break;
    case GLFW_HEARTBEAT_REPLY:
        m->u.heartbeat_reply.host_time_us = get_u32(&r);
        m->u.heartbeat_reply.mcu_time_us = get_u32(&r);
        break;
    case GLFW_TELEMETRY: {
        glfw_telemetry *t = &m->u.telemetry;
        t->state = get_u8(&r);
        t->flags = get_u8(&r);
        t->faults = get_u16(&r);
        t->last_target_seq = get_u16(&r);
        t->mcu_time_us = get_u32(&r);
        t->battery_mv = get_u16(&r);
        t->rx_errors = get_u16(&r);
        get_i16s(&r, t->q, N);
        get_i16s(&r, t->imu_quat, 4);
        get_i16s(&r, t->imu_gyro, 3);
        get_i16s(&r, t->imu_accel, 3);
        undefined = t->state > GLFW_STATE_FAULT;
        break;
    }
    case GLFW_ACK:
        m->u.ack.acked_type = get_u8(&r);
        m->u.ack.acked_seq = get_u16(&r);
        m->u.ack.code = get_u8(&r);
        break;
    default: break; /* no payload */
    }
    return undefined ? GLFW_REJECT_INVALID_VALUE : GLFW_REJECT_NONE;
}

/* ---------------------------------------------------------------- angles */

int16_t glfw__scale(float v, float lsb)
{
    float x = v / lsb;
    if (x >= 32767.0f) {
        return 32767;
    }
    if (x <= -32767.0f) {
        return -32767;
    }
    /* Round half away from zero, as C's lround (serial_protocol.md section 4). */
    int32_t c = (x >= 0.0f) ? (int32_t)(x + 0.5f) : -(int32_t)(-x + 0.5f);
    return (int16_t)c;
}

int16_t glfw_angle_to_counts(float rad)
{
    if (rad != rad) { /* NaN */
        return GLFW_ANGLE_NOT_AVAILABLE;
    }
    return glfw__scale(rad, GLFW_ANGLE_LSB);
}

float glfw_counts_to_angle(int16_t counts)
{
    return (float)counts * GLFW_ANGLE_LSB;
}
