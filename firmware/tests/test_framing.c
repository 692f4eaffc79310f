/*
 * Unit tests of the framing: the CRC check value, the example frames of serial_protocol.md
 * section 2.2 byte for byte, angle rounding, COBS vectors, and the decoder's resynchronisation
 * and rejection reasons.
 */
#include "check.h"

static void test_crc_check_value(void)
{
    CHECK(glfw_crc16((const uint8_t *)"123456789", 9) == 0x29B1);
}

static int frame_is(const glfw_message *m, const uint8_t *expected, size_t n)
{
    uint8_t out[GLFW_MAX_FRAME];
    size_t len = glfw_encode_frame(m, out, sizeof out);
    return len == n && memcmp(out, expected, n) == 0;
}

static void test_example_frames_of_section_2_2(void)
{
    static const uint8_t hello[] = {0x00, 0x02, 0x01, 0x01, 0x02, 0x01, 0x04, 0x0c, 0x0c, 0xbd, 0x00};
    static const uint8_t arm[] = {0x00, 0x03, 0x10, 0x01, 0x03, 0xce, 0xbc, 0x00};
    static const uint8_t ack[] = {0x00, 0x03, 0x84, 0x07, 0x03, 0x10, 0x01, 0x01, 0x03, 0x27, 0x7f, 0x00};
    static const uint8_t targets[] = {
        0x00, 0x03, 0x03, 0x02, 0x01, 0x01, 0x05, 0x1e, 0x0e, 0xc4, 0xe3, 0x01, 0x05, 0x1e,
        0x0e, 0xc4, 0xe3, 0x01, 0x05, 0x1e, 0x0e, 0xc4, 0xe3, 0x01, 0x07, 0x1e, 0x0e, 0xc4,
        0xe3, 0xf9, 0xe3, 0x00};
    glfw_message m = make(GLFW_HELLO);
    m.u.hello.version = 1;
    m.u.hello.joint_count = 12;
    m.seq = 0;
    CHECK(frame_is(&m, hello, sizeof hello));
    m = make(GLFW_ARM);
    m.seq = 1;
    CHECK(frame_is(&m, arm, sizeof arm));
    m = make(GLFW_ACK);
    m.seq = 7;
    m.u.ack.acked_type = GLFW_ARM;
    m.u.ack.acked_seq = 1;
    m.u.ack.code = GLFW_OK;
    CHECK(frame_is(&m, ack, sizeof ack));
    m = make(GLFW_TARGETS);
    m.seq = 2;
    for (int leg = 0; leg < 4; leg++) { /* (0, 0.7227, -1.4455) rad: ties rounded away */
        m.u.targets.q[3 * leg + 1] = 3614;
        m.u.targets.q[3 * leg + 2] = -7228;
    }
    CHECK(frame_is(&m, targets, sizeof targets));

    /* ...and the decoder reads each back. */
    glfw_decoder d;
    glfw_decoder_init(&d);
    glfw_rx_frame rx;
    int frames = 0;
    for (size_t i = 0; i < sizeof targets; i++) {
        if (glfw_decoder_push(&d, targets[i], &rx)) {
            frames++;
            CHECK(rx.reject == GLFW_REJECT_NONE);
            CHECK(rx.msg.type == GLFW_TARGETS && rx.msg.seq == 2);
            CHECK(rx.msg.u.targets.q[10] == 3614 && rx.msg.u.targets.q[11] == -7228);
        }
    }
    CHECK(frames == 1);
}

static void test_rounding_is_half_away_from_zero(void)
{
    CHECK(glfw__scale(2.5f, 1.0f) == 3 && glfw__scale(-2.5f, 1.0f) == -3);
    CHECK(glfw__scale(0.5f, 1.0f) == 1 && glfw__scale(-0.5f, 1.0f) == -1);
    CHECK(glfw__scale(1.4999f, 1.0f) == 1 && glfw__scale(-1.4999f, 1.0f) == -1);
    CHECK(glfw_angle_to_counts(0.0f) == 0);
    CHECK(glfw_angle_to_counts(1.0f) == 5000);
    CHECK(glfw_angle_to_counts(-1.0f) == -5000);
    CHECK(glfw_angle_to_counts(100.0f) == 32767);   /* saturates, never -32768 */
    CHECK(glfw_angle_to_counts(-100.0f) == -32767);
    float nan = 0.0f / 0.0f;
    CHECK(glfw_angle_to_counts(nan) == GLFW_ANGLE_NOT_AVAILABLE);
}

static void test_cobs_vectors(void)
{
    uint8_t out[300], back[300];
    static const uint8_t zero[] = {0x00};
    CHECK(glfw_cobs_encode(zero, 1, out) == 2 && out[0] == 1 && out[1] == 1);
    static const uint8_t mixed[] = {0x11, 0x22, 0x00, 0x33};
    CHECK(glfw_cobs_encode(mixed, 4, out) == 5);
    CHECK(out[0] == 3 && out[1] == 0x11 && out[2] == 0x22 && out[3] == 2 && out[4] == 0x33);
    CHECK(glfw_cobs_decode(out, 5, back) == 4 && memcmp(back, mixed, 4) == 0);
    uint8_t run[254];
    for (int i = 0; i < 254; i++) {
        run[i] = (uint8_t)(i % 255 + 1);
    }
    size_t n = glfw_cobs_encode(run, 254, out); /* n + 1 + n / 254 */
    CHECK(n == 256 && out[0] == 0xFF && out[255] == 1);
    CHECK(glfw_cobs_decode(out, n, back) == 254 && memcmp(back, run, 254) == 0);
    static const uint8_t past_end[] = {0x05, 0x11, 0x22};
    CHECK(glfw_cobs_decode(past_end, 3, back) == -1);
}

/* ------------------------------------------------------------------ decoder */

static int push_all(glfw_decoder *d, const uint8_t *data, size_t n, glfw_rx_frame *results,
                    int cap)
{
    int count = 0;
    glfw_rx_frame rx;
    for (size_t i = 0; i < n; i++) {
        if (glfw_decoder_push(d, data[i], &rx) && count < cap) {
            results[count++] = rx;
        }
    }
    return count;
}

static void test_decoder_resynchronises_and_names_each_rejection(void)
{
    glfw_decoder d;
    glfw_decoder_init(&d);
    glfw_rx_frame r[8];
    uint8_t frame[GLFW_MAX_FRAME];
    glfw_message arm = make(GLFW_ARM);
    arm.seq = 9;
    size_t n = glfw_encode_frame(&arm, frame, sizeof frame);

    static const uint8_t before_sync[] = {0x12, 0x34, 0x56};
    CHECK(push_all(&d, before_sync, sizeof before_sync, r, 8) == 0); /* ignored, not counted */
    CHECK(push_all(&d, frame, n, r, 8) == 1 && r[0].reject == GLFW_REJECT_NONE);

    uint8_t bad[GLFW_MAX_FRAME];
    memcpy(bad, frame, n);
    bad[3] ^= 0x40; /* a bit flip: the CRC catches it, the next frame decodes */
    CHECK(push_all(&d, bad, n, r, 8) == 1 && r[0].reject == GLFW_REJECT_CRC);
    CHECK(push_all(&d, frame, n, r, 8) == 1 && r[0].reject == GLFW_REJECT_NONE);

    /* A truncated frame runs into the next one's leading zero: one error, then intact. */
    CHECK(push_all(&d, frame, n - 3, r, 8) == 0);
    CHECK(push_all(&d, frame, n, r, 8) == 2);
    CHECK(r[0].reject == GLFW_REJECT_COBS && r[1].reject == GLFW_REJECT_NONE);

    static const uint8_t empty_chunks[] = {0x00, 0x00, 0x00};
    CHECK(push_all(&d, empty_chunks, 3, r, 8) == 0);

    static const uint8_t short_body[] = {0x00, 0x03, 0x10, 0x01, 0x00}; /* 3 bytes decoded */
    CHECK(push_all(&d, short_body, sizeof short_body, r, 8) == 1);
    CHECK(r[0].reject == GLFW_REJECT_SHORT);

    uint8_t big[300];
    big[0] = 0;
    memset(big + 1, 0x55, 298);
    big[299] = 0;
    CHECK(push_all(&d, big, 300, r, 8) == 1 && r[0].reject == GLFW_REJECT_OVERSIZE);
    CHECK(push_all(&d, frame, n, r, 8) == 1 && r[0].reject == GLFW_REJECT_NONE);

    /* Good CRC, unknown type / wrong size / undefined value: the header is known. */
    uint8_t body[8] = {0x7E, 0x05, 0x00};
    uint16_t crc = glfw_crc16(body, 3);
    body[3] = (uint8_t)crc;
    body[4] = (uint8_t)(crc >> 8);
    uint8_t wire[16] = {0};
    size_t len = glfw_cobs_encode(body, 5, wire + 1);
    wire[len + 1] = 0;
    CHECK(push_all(&d, wire, len + 2, r, 8) == 1);
    CHECK(r[0].reject == GLFW_REJECT_UNKNOWN_TYPE && r[0].has_header && r[0].msg.seq == 5);

    body[0] = GLFW_ARM; /* ARM with one payload byte */
    body[3] = 0x01;
    crc = glfw_crc16(body, 4);
    body[4] = (uint8_t)crc;
    body[5] = (uint8_t)(crc >> 8);
    len = glfw_cobs_encode(body, 6, wire + 1);
    wire[len + 1] = 0;
    CHECK(push_all(&d, wire, len + 2, r, 8) == 1 && r[0].reject == GLFW_REJECT_BAD_LENGTH);

    glfw_message rest = make(GLFW_SET_REST);
    rest.u.rest.q[4] = GLFW_ANGLE_NOT_AVAILABLE;
    n = glfw_encode_frame(&rest, frame, sizeof frame);
    CHECK(push_all(&d, frame, n, r, 8) == 1 && r[0].reject == GLFW_REJECT_INVALID_VALUE);
}

void run_framing_tests(void)
{
    test_crc_check_value();
    test_example_frames_of_section_2_2();
    test_rounding_is_half_away_from_zero();
    test_cobs_vectors();
    test_decoder_resynchronises_and_names_each_rejection();
}
