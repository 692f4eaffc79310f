#include "fake_board.h"

static uint32_t fake_micros(void *ctx) { return ((fake_board *)ctx)->now_us; }

static size_t fake_read(void *ctx, uint8_t *buf, size_t cap)
{
    fake_board *b = ctx;
    size_t n = 0;
    while (n < cap && b->rx_pos < b->rx_len) {
        buf[n++] = b->rx[b->rx_pos++];
    }
    return n;
}

static void fake_write(void *ctx, const uint8_t *buf, size_t n)
{
    fake_board *b = ctx;
    for (size_t i = 0; i < n && b->tx_len < FAKE_TX_CAP; i++) {
        b->tx[b->tx_len++] = buf[i];
    }
}

static void fake_servo_write(void *ctx, const float q[GLFW_NUM_JOINTS], int torque_on)
{
    fake_board *b = ctx;
    b->torque = torque_on;
    b->servo_writes++;
    if (torque_on) {
        for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
            b->servo_q[i] = q[i];
        }
    }
}

static int fake_servo_read(void *ctx, float q[GLFW_NUM_JOINTS])
{
    fake_board *b = ctx;
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        q[i] = b->servo_q[i];
    }
    return 1;
}

void fake_init(fake_board *b, int feedback)
{
    b->now_us = 1000;
    b->rx_len = b->rx_pos = 0;
    b->tx_len = b->tx_pos = 0;
    glfw_decoder_init(&b->tx_decoder);
    b->torque = 0;
    b->servo_writes = 0;
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        b->servo_q[i] = 0.1f * (float)(i % 3); /* not the rest pose: parking has to move */
        b->board.boot_q_rad[i] = b->servo_q[i];
    }
    b->board.low_battery_mv = 0;
    b->board.default_telemetry_rate_hz = 100;
    glfw_hal hal = {.ctx = b,
                    .micros = fake_micros,
                    .serial_read = fake_read,
                    .serial_write = fake_write,
                    .servo_write = fake_servo_write,
                    .servo_read = feedback ? fake_servo_read : NULL};
    b->hal = hal;
}

void fake_feed(fake_board *b, const uint8_t *data, size_t n)
{
    if (b->rx_pos == b->rx_len) {
        b->rx_pos = b->rx_len = 0;
    }
    for (size_t i = 0; i < n && b->rx_len < FAKE_RX_CAP; i++) {
        b->rx[b->rx_len++] = data[i];
    }
}

void fake_send(fake_board *b, glfw_message *m, uint16_t seq)
{
    uint8_t frame[GLFW_MAX_FRAME];
    m->seq = seq;
    size_t n = glfw_encode_frame(m, frame, sizeof frame);
    fake_feed(b, frame, n);
}

int fake_next(fake_board *b, glfw_message *out)
{
    glfw_rx_frame rx;
    while (b->tx_pos < b->tx_len) {
        if (glfw_decoder_push(&b->tx_decoder, b->tx[b->tx_pos++], &rx) &&
            rx.reject == GLFW_REJECT_NONE) {
            *out = rx.msg;
            return 1;
        }
    }
    return 0;
}

void fake_drain(fake_board *b)
{
    glfw_message m;
    while (fake_next(b, &m)) {
    }
}
