/*
 * A board for the core's unit tests: a fake clock the test advances, a receive buffer the test
 * fills with frames, a transmit buffer the test decodes, and servos that reach their setpoint
 * at once (or report nothing: no position feedback).
 */
#ifndef FAKE_BOARD_H
#define FAKE_BOARD_H

#include "gaitlab_fw.h"

#define FAKE_RX_CAP 16384
#define FAKE_TX_CAP 65536

typedef struct {
    uint32_t now_us;
    uint8_t rx[FAKE_RX_CAP];
    size_t rx_len, rx_pos;
    uint8_t tx[FAKE_TX_CAP];
    size_t tx_len, tx_pos;
    glfw_decoder tx_decoder; /* the host's view of what the firmware sent */
    float servo_q[GLFW_NUM_JOINTS];
    int torque;
    int servo_writes;
    glfw_hal hal;
    glfw_board board;
} fake_board;

/* feedback: the servos report their position (else telemetry q is the setpoint). */
void fake_init(fake_board *b, int feedback);
/* Append raw bytes to what the firmware will read. */
void fake_feed(fake_board *b, const uint8_t *data, size_t n);
/* Append one host frame (type, seq, payload from m). */
void fake_send(fake_board *b, glfw_message *m, uint16_t seq);
/* Next message the firmware sent since the last call; 0 when there is none. */
int fake_next(fake_board *b, glfw_message *out);
/* Drop everything the firmware sent so far. */
void fake_drain(fake_board *b);

#endif
