/*
 * Unit tests of the state machine against a fake clock and a fake board (no OS, no sleeps):
 * handshake, configuration, arming, targets, watchdog, parking, e-stop, faults, the stall rule.
 */
#include "check.h"

/* Queue a HELLO of this protocol version (12 joints) with seq 0. */
static void send_hello(fake_board *b, uint16_t version)
{
    glfw_message hello = make(GLFW_HELLO);
    hello.u.hello.version = version;
    hello.u.hello.joint_count = N;
    fake_send(b, &hello, 0);
}

static void run_ms(glfw_fw *fw, fake_board *b, int ms)
{
    for (int i = 0; i < ms; i++) {
        b->now_us += 1000;
        glfw_step(fw);
    }
}

/* The last message of this type the firmware sent (read since the last call); count of them. */
static int last_of(fake_board *b, uint8_t type, glfw_message *out)
{
    glfw_message m;
    int count = 0;
    while (fake_next(b, &m)) {
        if (m.type == type) {
            *out = m;
            count++;
        }
    }
    return count;
}

/* Send a command, run one iteration, return its ACK code (-1: no ACK for it). */
static int command(glfw_fw *fw, fake_board *b, glfw_message *m, uint16_t seq)
{
    fake_drain(b);
    fake_send(b, m, seq);
    run_ms(fw, b, 1);
    glfw_message r;
    int code = -1;
    while (fake_next(b, &r)) {
        if (r.type == GLFW_ACK && r.u.ack.acked_type == m->type && r.u.ack.acked_seq == seq) {
            code = r.u.ack.code;
        }
    }
    return code;
}

static int simple(glfw_fw *fw, fake_board *b, uint8_t type, uint16_t seq)
{
    glfw_message m = make(type);
    return command(fw, b, &m, seq);
}

/* Run ms iterations; the last TELEMETRY sent meanwhile, with the faults of all of them
 * (events are reported once, in whichever frame came next). */
static glfw_telemetry telemetry_after(glfw_fw *fw, fake_board *b, int ms)
{
    glfw_message t = make(0), m;
    uint16_t faults = 0;
    int count = 0;
    fake_drain(b);
    run_ms(fw, b, ms);
    while (fake_next(b, &m)) {
        if (m.type == GLFW_TELEMETRY) {
            t = m;
            faults |= m.u.telemetry.faults;
            count++;
        }
    }
    CHECK(count > 0);
    t.u.telemetry.faults = faults;
    return t.u.telemetry;
}

static void send_targets(fake_board *b, int16_t value, uint16_t seq)
{
    glfw_message m = make(GLFW_TARGETS);
    for (int i = 0; i < N; i++) {
        m.u.targets.q[i] = value;
    }
    fake_send(b, &m, seq);
}

/* Boot, handshake, CONFIGURE (100 ms hold, 1 s limp, 100 Hz), limits +-2 rad at 2 rad/s,
 * rest pose all zero. */
static void session(glfw_fw *fw, fake_board *b, int feedback)
{
    fake_init(b, feedback);
    glfw_init(fw, &b->hal, &b->board);
    send_hello(b, 1);
    glfw_message c = make(GLFW_CONFIGURE);
    c.u.configure.hold_timeout_ms = 100;
    c.u.configure.limp_timeout_ms = 1000;
    c.u.configure.telemetry_rate_hz = 100;
    c.u.configure.park_speed_mrad_s = 500;
    c.u.configure.park_timeout_ms = 3000;
    CHECK(command(fw, b, &c, 1) == GLFW_OK);
    glfw_message l = make(GLFW_SET_LIMITS);
    for (int i = 0; i < N; i++) {
        l.u.limits.lower[i] = -10000;
        l.u.limits.upper[i] = 10000;
        l.u.limits.max_speed[i] = 2000;
    }
    CHECK(command(fw, b, &l, 2) == GLFW_OK);
    glfw_message r = make(GLFW_SET_REST);
    CHECK(command(fw, b, &r, 3) == GLFW_OK);
}

static glfw_fw fw; /* large: static, as on a board */
static fake_board board;

static void test_nothing_before_the_handshake_except_estop(void)
{
    fake_init(&board, 1);
    glfw_init(&fw, &board.hal, &board.board);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_IDLE && !glfw_torque_on(&fw));
    glfw_message m = make(GLFW_HEARTBEAT);
    CHECK(command(&fw, &board, &m, 0) == -1); /* no reply, no ACK */
    CHECK(fw.stats.rx_errors == 0 && fw.stats.frames_sent == 0);
    CHECK(simple(&fw, &board, GLFW_ARM, 1) == GLFW_NO_HANDSHAKE);
    CHECK(simple(&fw, &board, GLFW_ESTOP, 2) == GLFW_OK);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_ESTOP);

    /* A HELLO of another version: answered, but no telemetry and commands still refused. */
    send_hello(&board, 2);
    run_ms(&fw, &board, 50);
    glfw_message r = make(0);
    CHECK(last_of(&board, GLFW_HELLO_REPLY, &r) == 1 && r.u.hello_reply.version == 1);
    CHECK(r.u.hello_reply.state == GLFW_STATE_ESTOP);
    run_ms(&fw, &board, 50);
    CHECK(last_of(&board, GLFW_TELEMETRY, &r) == 0);
    CHECK(simple(&fw, &board, GLFW_CLEAR, 4) == GLFW_NO_HANDSHAKE);
}

static void test_handshake_starts_telemetry_at_the_configured_rate(void)
{
    session(&fw, &board, 1);
    glfw_message r = make(0);
    fake_drain(&board);
    run_ms(&fw, &board, 1000);
    int count = last_of(&board, GLFW_TELEMETRY, &r);
    CHECK(count >= 99 && count <= 101);
    CHECK(r.u.telemetry.state == GLFW_STATE_IDLE);
    CHECK(r.u.telemetry.flags == (GLFW_FLAG_LIMITS_SET | GLFW_FLAG_REST_SET));
    CHECK(r.u.telemetry.q[1] == 500 && r.u.telemetry.q[2] == 1000); /* the boot pose */
    CHECK(r.u.telemetry.imu_quat[0] == 16384 && r.u.telemetry.imu_accel[2] == 0);
    glfw_message hb = make(GLFW_HEARTBEAT);
    hb.u.heartbeat.host_time_us = 0xDEADBEEFu;
    fake_send(&board, &hb, 10);
    run_ms(&fw, &board, 1);
    CHECK(last_of(&board, GLFW_HEARTBEAT_REPLY, &r) == 1);
    CHECK(r.u.heartbeat_reply.host_time_us == 0xDEADBEEFu);
    CHECK(r.u.heartbeat_reply.mcu_time_us == board.now_us);
}

static void test_configuration_is_checked_and_refused_while_armed(void)
{
    session(&fw, &board, 1);
    glfw_message c = make(GLFW_CONFIGURE);
    c.u.configure.hold_timeout_ms = 5; /* below 10 ms */
    c.u.configure.telemetry_rate_hz = 100;
    c.u.configure.park_timeout_ms = 3000;
    CHECK(command(&fw, &board, &c, 20) == GLFW_INVALID_VALUE);
    CHECK(fw.hold_ms == 100);
    glfw_message l = make(GLFW_SET_LIMITS);
    for (int i = 0; i < N; i++) {
        l.u.limits.lower[i] = 100;
        l.u.limits.upper[i] = 100; /* lower == upper */
        l.u.limits.max_speed[i] = 1;
    }
    CHECK(command(&fw, &board, &l, 21) == GLFW_INVALID_VALUE);
    CHECK(fw.upper[0] == 10000);
    glfw_message r = make(GLFW_SET_REST);
    r.u.rest.q[0] = 20000; /* outside the limits */
    CHECK(command(&fw, &board, &r, 22) == GLFW_INVALID_VALUE);
    CHECK(simple(&fw, &board, GLFW_ARM, 23) == GLFW_OK);
    c.u.configure.hold_timeout_ms = 100;
    CHECK(command(&fw, &board, &c, 24) == GLFW_BAD_STATE);
    CHECK(simple(&fw, &board, GLFW_ARM, 25) == GLFW_OK); /* a retransmission is harmless */
}

/* Limits all [lower, upper] counts at 2 rad/s. */
static glfw_message limits_msg(int16_t lower, int16_t upper)
{
    glfw_message l = make(GLFW_SET_LIMITS);
    for (int i = 0; i < N; i++) {
        l.u.limits.lower[i] = lower;
        l.u.limits.upper[i] = upper;
        l.u.limits.max_speed[i] = 2000;
    }
    return l;
}

static void test_calibration_while_holding_a_pose_clamps_nothing(void)
{
    session(&fw, &board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    send_targets(&board, 500, 6); /* 0.1 rad, reached within 200 ms */
    run_ms(&fw, &board, 50);
    send_targets(&board, 500, 7);
    run_ms(&fw, &board, 50);
    send_targets(&board, 500, 8);
    run_ms(&fw, &board, 50);
    send_targets(&board, 500, 9);
    run_ms(&fw, &board, 50);
    CHECK(fw.setpoint[0] > 0.0999f && fw.setpoint[0] < 0.1001f);

    /* A lower limit above the held target would clamp it (a jump): refused, nothing changed. */
    glfw_message l = limits_msg(600, 10000);
    CHECK(command(&fw, &board, &l, 10) == GLFW_BAD_STATE);
    CHECK(fw.lower[0] == -10000 && glfw_get_state(&fw) == GLFW_STATE_ARMED);
    l = limits_msg(-9000, 499); /* one count below the target */
    CHECK(command(&fw, &board, &l, 11) == GLFW_BAD_STATE);
    CHECK(fw.upper[0] == 10000);
    l = limits_msg(-9000, 10000);
    l.u.limits.lower[3] = 9999;
    l.u.limits.upper[3] = 9999; /* invalid values are still INVALID_VALUE */
    CHECK(command(&fw, &board, &l, 12) == GLFW_INVALID_VALUE);

    /* The upper limit exactly at the held target: accepted, still armed, nothing moves. */
    l = limits_msg(-9000, 500);
    CHECK(command(&fw, &board, &l, 13) == GLFW_OK);
    CHECK(fw.upper[0] == 500 && fw.lower[11] == -9000 && glfw_get_state(&fw) == GLFW_STATE_ARMED);
    send_targets(&board, 500, 14);
    glfw_telemetry t = telemetry_after(&fw, &board, 30);
    CHECK((t.faults & (GLFW_FAULT_TARGET_CLAMPED | GLFW_FAULT_SPEED_LIMITED)) == 0);
    CHECK(t.q[0] == 500 && t.state == GLFW_STATE_ARMED);

    /* SET_REST while armed: within the limits only. */
    glfw_message r = make(GLFW_SET_REST);
    r.u.rest.q[0] = 600; /* above the new upper limit */
    CHECK(command(&fw, &board, &r, 15) == GLFW_INVALID_VALUE);
    r.u.rest.q[0] = 100;
    CHECK(command(&fw, &board, &r, 16) == GLFW_OK);
    CHECK(fw.rest[0] > 0.0199f && fw.rest[0] < 0.0201f);

    /* In HOLD (no targets for 100 ms) the same rule. */
    run_ms(&fw, &board, 150);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_HOLD);
    l = limits_msg(501, 10000);
    CHECK(command(&fw, &board, &l, 17) == GLFW_BAD_STATE);
    l = limits_msg(-10000, 10000);
    CHECK(command(&fw, &board, &l, 18) == GLFW_OK);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_HOLD && fw.upper[0] == 10000);
}

static void test_arm_needs_limits_and_seeds_from_the_measured_pose(void)
{
    fake_init(&board, 1);
    glfw_init(&fw, &board.hal, &board.board);
    send_hello(&board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 1) == GLFW_NOT_CONFIGURED);
    session(&fw, &board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    /* Ordering rule: the telemetry after the ACK already says ARMED, torque on. */
    glfw_telemetry t = telemetry_after(&fw, &board, 10);
    CHECK(t.state == GLFW_STATE_ARMED && (t.flags & GLFW_FLAG_TORQUE_ON));
    CHECK(t.q[1] == 500 && t.q[2] == 1000); /* nothing moved */
}

static void test_targets_are_clamped_slewed_and_sequenced(void)
{
    session(&fw, &board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    send_targets(&board, 500, 100); /* 0.1 rad: close to joint 1's 0.1 rad, others move */
    glfw_telemetry t = telemetry_after(&fw, &board, 10);
    CHECK(t.last_target_seq == 100);
    CHECK((t.faults & GLFW_FAULT_TARGET_CLAMPED) == 0);
    /* 0.1 rad away at 2 rad/s: more than 2 x 2 rad/s x 1/300 s? no (0.0133); joint 2 is 0.1 rad
     * from its seed: flagged. */
    CHECK(t.faults & GLFW_FAULT_SPEED_LIMITED);
    t = telemetry_after(&fw, &board, 200);
    CHECK(t.q[0] == 500 && t.q[2] == 500); /* reached at the speed limit */

    send_targets(&board, 30000, 101); /* beyond the +2 rad limit */
    t = telemetry_after(&fw, &board, 20);
    CHECK(t.faults & GLFW_FAULT_TARGET_CLAMPED);
    CHECK(fw.target[0] > 1.999f && fw.target[0] < 2.001f);
    /* After 20 ms at 2 rad/s the setpoint moved 0.04 rad, not 1.9 rad. */
    float moved = fw.setpoint[0] - 0.1f;
    CHECK(moved > 0.039f && moved < 0.041f);

    send_targets(&board, 0, 101); /* d = 0: a duplicate, never applied */
    run_ms(&fw, &board, 5);
    CHECK(fw.stats.targets_duplicate == 1 && fw.target[0] > 1.9f);
    send_targets(&board, 0, 90); /* older: late */
    run_ms(&fw, &board, 5);
    CHECK(fw.stats.targets_late == 1 && fw.target[0] > 1.9f);
    send_targets(&board, 0, (uint16_t)(101 + 40)); /* frames lost in between: applied */
    run_ms(&fw, &board, 5);
    CHECK(fw.target[0] == 0.0f && fw.last_target_seq == 141);
    CHECK((t.faults & GLFW_FAULT_RX_ERROR) == 0 && fw.stats.rx_errors == 0);
}

static void test_watchdog_holds_then_goes_limp_and_parks(void)
{
    session(&fw, &board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    for (int i = 0; i < 30; i++) { /* 300 Hz-ish for 100 ms */
        send_targets(&board, 200, (uint16_t)(6 + i));
        run_ms(&fw, &board, 3);
    }
    run_ms(&fw, &board, 97); /* 99 ms after the last target */
    CHECK(glfw_get_state(&fw) == GLFW_STATE_ARMED);
    run_ms(&fw, &board, 2); /* 101 ms after the last target */
    CHECK(glfw_get_state(&fw) == GLFW_STATE_HOLD);
    glfw_telemetry t = telemetry_after(&fw, &board, 10);
    CHECK(t.state == GLFW_STATE_HOLD && (t.faults & GLFW_FAULT_WATCHDOG));
    CHECK(t.flags & GLFW_FLAG_TORQUE_ON);

    send_targets(&board, 200, 40); /* a target in HOLD: ARMED again */
    run_ms(&fw, &board, 1);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_ARMED);

    run_ms(&fw, &board, 101 + 999);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_HOLD);
    run_ms(&fw, &board, 2);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_LIMP);
    CHECK(glfw_torque_on(&fw) && fw.parking); /* parking at the rest pose, torque on */
    t = telemetry_after(&fw, &board, 10);
    CHECK(t.state == GLFW_STATE_LIMP && (t.faults & GLFW_FAULT_WATCHDOG));
    send_targets(&board, 200, 41); /* ignored in LIMP */
    run_ms(&fw, &board, 1);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_LIMP && fw.stats.targets_ignored == 1);
    run_ms(&fw, &board, 200); /* 0.04 rad at 0.5 rad/s: 80 ms */
    CHECK(!glfw_torque_on(&fw) && !board.torque);
    t = telemetry_after(&fw, &board, 10);
    CHECK(t.q[0] >= -50 && t.q[0] <= 50 && (t.flags & GLFW_FLAG_TORQUE_ON) == 0); /* 0.01 rad */
    CHECK(simple(&fw, &board, GLFW_ARM, 42) == GLFW_OK); /* LIMP -> ARMED */
    CHECK(simple(&fw, &board, GLFW_DISARM, 43) == GLFW_OK);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_IDLE);
}

static void test_estop_latches_across_hello_and_clear_leaves_it_disarmed(void)
{
    session(&fw, &board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    CHECK(simple(&fw, &board, GLFW_ESTOP, 6) == GLFW_OK);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_ESTOP && !board.torque && !fw.parking);
    CHECK(simple(&fw, &board, GLFW_ARM, 7) == GLFW_ESTOP_LATCHED);
    CHECK(simple(&fw, &board, GLFW_DISARM, 8) == GLFW_ESTOP_LATCHED);
    send_hello(&board, 1);
    run_ms(&fw, &board, 1);
    glfw_message r = make(0);
    CHECK(last_of(&board, GLFW_HELLO_REPLY, &r) == 1);
    CHECK(r.u.hello_reply.state == GLFW_STATE_ESTOP);
    CHECK(r.u.hello_reply.capabilities == GLFW_CAP_POSITION_FEEDBACK);
    CHECK(simple(&fw, &board, GLFW_CLEAR, 1) == GLFW_OK);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_IDLE && !glfw_torque_on(&fw));
}

static void test_hello_while_armed_disarms_and_forgets_the_sequence(void)
{
    session(&fw, &board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    send_targets(&board, 100, 5000);
    run_ms(&fw, &board, 1);
    send_hello(&board, 1);
    run_ms(&fw, &board, 1);
    glfw_message r = make(0);
    CHECK(last_of(&board, GLFW_HELLO_REPLY, &r) == 1);
    CHECK(r.u.hello_reply.state == GLFW_STATE_IDLE); /* the state after the HELLO */
    CHECK(simple(&fw, &board, GLFW_ARM, 1) == GLFW_OK);
    send_targets(&board, 300, 2); /* seq went "backwards": a new session, applied */
    run_ms(&fw, &board, 1);
    CHECK(fw.last_target_seq == 2 && fw.target[0] > 0.059f);
}

static void test_rejected_frames_are_counted_and_answered_by_type(void)
{
    session(&fw, &board, 1);
    uint8_t garbage[40];
    for (int i = 0; i < 40; i++) {
        garbage[i] = (uint8_t)(0x31 + i);
    }
    fake_feed(&board, garbage, sizeof garbage); /* glued to the previous delimiter: 1 chunk */
    static const uint8_t end[] = {0x00};
    fake_feed(&board, end, 1);
    glfw_telemetry t = telemetry_after(&fw, &board, 20);
    CHECK(t.rx_errors == 1 && (t.faults & GLFW_FAULT_RX_ERROR));
    glfw_message rest = make(GLFW_SET_REST);
    rest.u.rest.q[0] = GLFW_ANGLE_NOT_AVAILABLE;
    int code = command(&fw, &board, &rest, 30);
    CHECK(code == GLFW_INVALID_VALUE);
    CHECK(fw.stats.rx_errors == 2);
    glfw_message targets = make(GLFW_TARGETS);
    targets.u.targets.q[3] = GLFW_ANGLE_NOT_AVAILABLE;
    CHECK(command(&fw, &board, &targets, 31) == -1); /* counted, never answered */
    CHECK(fw.stats.rx_errors == 3);
    t = telemetry_after(&fw, &board, 20);
    CHECK(t.rx_errors == 3);
    t = telemetry_after(&fw, &board, 20);
    CHECK((t.faults & GLFW_FAULT_RX_ERROR) == 0); /* an event: reported once */
}

static void test_a_stall_holds_and_discards_the_backlog(void)
{
    session(&fw, &board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    send_targets(&board, 100, 10);
    run_ms(&fw, &board, 3);
    /* The loop freezes for 500 ms while the host keeps streaming targets. */
    for (int i = 0; i < 150; i++) {
        send_targets(&board, (int16_t)(1000 + i), (uint16_t)(11 + i));
    }
    fake_drain(&board);
    board.now_us += 500000;
    glfw_step(&fw);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_HOLD);
    CHECK(fw.last_target_seq == 10 && fw.stats.stalls == 1);
    CHECK(fw.stats.rx_errors == 0 && fw.stats.bytes_discarded == 150u * 32u);
    glfw_message r = make(0);
    CHECK(last_of(&board, GLFW_TELEMETRY, &r) == 1);
    CHECK(r.u.telemetry.state == GLFW_STATE_HOLD && (r.u.telemetry.faults & GLFW_FAULT_WATCHDOG));
    CHECK(r.u.telemetry.last_target_seq == 10);
    send_targets(&board, 1200, 200); /* a target sent after the stall: applied, ARMED */
    run_ms(&fw, &board, 1);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_ARMED && fw.last_target_seq == 200);

    /* Longer than hold + limp: straight to LIMP. */
    send_targets(&board, 1200, 201);
    board.now_us += 1200000;
    glfw_step(&fw);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_LIMP && fw.last_target_seq == 200);
}

static void test_fault_conditions_stop_and_need_a_clear(void)
{
    session(&fw, &board, 1);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    glfw_set_condition(&fw, GLFW_FAULT_OVER_TEMPERATURE, 1);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_FAULT && !glfw_torque_on(&fw));
    CHECK(simple(&fw, &board, GLFW_ARM, 6) == GLFW_FAULT_ACTIVE);
    CHECK(simple(&fw, &board, GLFW_CLEAR, 7) == GLFW_FAULT_ACTIVE);
    glfw_telemetry t = telemetry_after(&fw, &board, 20);
    CHECK(t.state == GLFW_STATE_FAULT && (t.faults & GLFW_FAULT_OVER_TEMPERATURE));
    glfw_set_condition(&fw, GLFW_FAULT_OVER_TEMPERATURE, 0);
    CHECK(simple(&fw, &board, GLFW_CLEAR, 8) == GLFW_OK);
    CHECK(glfw_get_state(&fw) == GLFW_STATE_IDLE);
}

static void test_without_feedback_the_setpoint_is_reported_as_estimated(void)
{
    session(&fw, &board, 0);
    CHECK(glfw_capabilities(&fw) == 0);
    CHECK(simple(&fw, &board, GLFW_ARM, 5) == GLFW_OK);
    send_targets(&board, 400, 6);
    glfw_telemetry t = telemetry_after(&fw, &board, 5);
    CHECK(t.flags & GLFW_FLAG_Q_ESTIMATED);
    CHECK(t.q[0] > 0 && t.q[0] < 400); /* on its way at the speed limit */
}

void run_machine_tests(void)
{
    test_nothing_before_the_handshake_except_estop();
    test_handshake_starts_telemetry_at_the_configured_rate();
    test_configuration_is_checked_and_refused_while_armed();
    test_calibration_while_holding_a_pose_clamps_nothing();
    test_arm_needs_limits_and_seeds_from_the_measured_pose();
    test_targets_are_clamped_slewed_and_sequenced();
    test_watchdog_holds_then_goes_limp_and_parks();
    test_estop_latches_across_hello_and_clear_leaves_it_disarmed();
    test_hello_while_armed_disarms_and_forgets_the_sequence();
    test_rejected_frames_are_counted_and_answered_by_type();
    test_a_stall_holds_and_discards_the_backlog();
    test_fault_conditions_stop_and_need_a_clear();
    test_without_feedback_the_setpoint_is_reported_as_estimated();
}
