/*
 * gaitlab-fw-codec: the core's message encoder and frame decoder on stdin/stdout, so that a
 * test can compare them with gaitlab's Python implementation byte for byte.
 *
 *   E <type> <seq> <field values in payload order...>  ->  <wire bytes in hex>
 *   D <wire bytes in hex>                              ->  <type> <seq> <field values...>
 *                                                          or REJECT <reason number>
 *
 * Arrays are flattened in payload order (TARGETS: 12 values; TELEMETRY: q then imu_*).
 * One answer line per request line; "ERROR <why>" for a request it cannot parse.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "gaitlab_fw.h"

#define N GLFW_NUM_JOINTS
#define MAX_VALUES 64

/* Copies between the message's fields and a flat list of values, in payload order. A field
 * visitor: with to_msg set, values are written into the message, else read from it. */
typedef struct {
    long *v;
    int n;
    int to_msg;
} visit;

static void u8(visit *x, uint8_t *f)
{
    if (x->to_msg) {
        *f = (uint8_t)x->v[x->n];
    } else {
        x->v[x->n] = *f;
    }
    x->n++;
}

static void u16(visit *x, uint16_t *f)
{
    if (x->to_msg) {
        *f = (uint16_t)x->v[x->n];
    } else {
        x->v[x->n] = *f;
    }
    x->n++;
}

static void u32(visit *x, uint32_t *f)
{
    if (x->to_msg) {
        *f = (uint32_t)x->v[x->n];
    } else {
        x->v[x->n] = (long)*f;
    }
    x->n++;
}

static void i16s(visit *x, int16_t *f, int count)
{
    for (int i = 0; i < count; i++, x->n++) {
        if (x->to_msg) {
            f[i] = (int16_t)x->v[x->n];
        } else {
            x->v[x->n] = f[i];
        }
    }
}

static void u16s(visit *x, uint16_t *f, int count)
{
    for (int i = 0; i < count; i++) {
        u16(x, &f[i]);
    }
}

static void fields(glfw_message *m, visit *x)
{
    switch (m->type) {
    case GLFW_HELLO:
        u16(x, &m->u.hello.version);
        u8(x, &m->u.hello.joint_count);
        break;
    case GLFW_HEARTBEAT: u32(x, &m->u.heartbeat.host_time_us); break;
    case GLFW_TARGETS: i16s(x, m->u.targets.q, N); break;
    case GLFW_SET_REST: i16s(x, m->u.rest.q, N); break;
    case GLFW_CONFIGURE:
        u16(x, &m->u.configure.hold_timeout_ms);
        u16(x, &m->u.configure.limp_timeout_ms);
        u16(x, &m->u.configure.telemetry_rate_hz);
        u16(x, &m->u.configure.park_speed_mrad_s);
        u16(x, &m->u.configure.park_timeout_ms);
        break;
    case GLFW_SET_LIMITS:
        i16s(x, m->u.limits.lower, N);
        i16s(x, m->u.limits.upper, N);
        u16s(x, m->u.limits.max_speed, N);
        break;
    case GLFW_HELLO_REPLY:
        u16(x, &m->u.hello_reply.version);
        u8(x, &m->u.hello_reply.joint_count);
        u8(x, &m->u.hello_reply.capabilities);
        u8(x, &m->u.hello_reply.firmware_major);
        u8(x, &m->u.hello_reply.firmware_minor);
        u8(x, &m->u.hello_reply.state);
        break;
    case GLFW_HEARTBEAT_REPLY:
        u32(x, &m->u.heartbeat_reply.host_time_us);
        u32(x, &m->u.heartbeat_reply.mcu_time_us);
        break;
    case GLFW_TELEMETRY: {
        glfw_telemetry *t = &m->u.telemetry;
        u8(x, &t->state);
        u8(x, &t->flags);
        u16(x, &t->faults);
        u16(x, &t->last_target_seq);
        u32(x, &t->mcu_time_us);
        u16(x, &t->battery_mv);
        u16(x, &t->rx_errors);
        i16s(x, t->q, N);
        i16s(x, t->imu_quat, 4);
        i16s(x, t->imu_gyro, 3);
        i16s(x, t->imu_accel, 3);
        break;
    }
    case GLFW_ACK:
        u8(x, &m->u.ack.acked_type);
        u16(x, &m->u.ack.acked_seq);
        u8(x, &m->u.ack.code);
        break;
    default: break;
    }
}

static void encode(char *args)
{
    long v[MAX_VALUES + 2];
    int n = 0;
    for (char *tok = strtok(args, " \t\n"); tok != NULL; tok = strtok(NULL, " \t\n")) {
        if (n == MAX_VALUES + 2) {
            puts("ERROR too many values");
            return;
        }
        v[n++] = strtol(tok, NULL, 0);
    }
    if (n < 2 || glfw_payload_size((uint8_t)v[0]) < 0) {
        puts("ERROR expected a known type and a seq");
        return;
    }
    glfw_message m;
    memset(&m, 0, sizeof m);
    m.type = (uint8_t)v[0];
    m.seq = (uint16_t)v[1];
    long scratch[MAX_VALUES];
    visit count = {scratch, 0, 0};
    glfw_message probe = m;
    fields(&probe, &count); /* how many values this type has */
    if (count.n != n - 2) {
        printf("ERROR type 0x%02x takes %d values, got %d\n", m.type, count.n, n - 2);
        return;
    }
    visit x = {v + 2, 0, 1};
    fields(&m, &x);
    uint8_t wire[GLFW_MAX_FRAME];
    size_t len = glfw_encode_frame(&m, wire, sizeof wire);
    for (size_t i = 0; i < len; i++) {
        printf("%02x", wire[i]);
    }
    putchar('\n');
}

static void decode(const char *hex)
{
    glfw_decoder d;
    glfw_rx_frame rx;
    glfw_decoder_init(&d);
    int done = 0;
    for (const char *p = hex; p[0] && p[1] && !done; p += 2) {
        char byte[3] = {p[0], p[1], 0};
        if (p[0] == '\n') {
            break;
        }
        done = glfw_decoder_push(&d, (uint8_t)strtol(byte, NULL, 16), &rx);
    }
    if (!done) {
        puts("ERROR no complete frame");
        return;
    }
    if (rx.reject != GLFW_REJECT_NONE) {
        printf("REJECT %d\n", (int)rx.reject);
        return;
    }
    long v[MAX_VALUES];
    visit x = {v, 0, 0};
    fields(&rx.msg, &x);
    printf("%d %d", rx.msg.type, rx.msg.seq);
    for (int i = 0; i < x.n; i++) {
        printf(" %ld", v[i]);
    }
    putchar('\n');
}

int main(void)
{
    static char line[4096];
    while (fgets(line, sizeof line, stdin) != NULL) {
        if (line[0] == 'E' && line[1] == ' ') {
            encode(line + 2);
        } else if (line[0] == 'D' && line[1] == ' ') {
            decode(line + 2);
        } else {
            puts("ERROR expected E or D");
        }
        fflush(stdout);
    }
    return 0;
}
