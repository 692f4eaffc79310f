/*
 * gaitlab reference firmware: the portable core (C99, freestanding).
 *
 * Implements gaitlab's serial protocol, version 1 (gaitlab/backends/serial_protocol.md):
 * COBS framing with CRC-16/CCITT-FALSE, every message, and the firmware state machine (BOOT,
 * IDLE, ARMED, HOLD, LIMP, ESTOP, FAULT) with its command watchdog, joint and speed limits,
 * parking at the rest pose and telemetry.
 *
 * No malloc, no stdio, no OS calls: all state lives in one glfw_fw the board allocates
 * (statically), and time and I/O go through the glfw_hal function table. A board calls
 * glfw_init() once and glfw_step() as often as it can (at least 300 Hz, preferably 1 kHz).
 *
 * Units inside the core are SI (rad, rad/s, s; times in microseconds as uint32_t, compared by
 * unsigned difference so the 71.6-minute wrap of micros() is harmless). Wire integers are
 * converted in messages.c only.
 */
#ifndef GAITLAB_FW_H
#define GAITLAB_FW_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* ------------------------------------------------------------------ protocol constants */

#define GLFW_PROTOCOL_VERSION 1u
#define GLFW_NUM_JOINTS 12
#define GLFW_FIRMWARE_MAJOR 0u
#define GLFW_FIRMWARE_MINOR 1u

/** One wire count of a joint angle [rad]. */
#define GLFW_ANGLE_LSB 2e-4f
/** Wire value of a measured angle that is not available (never a valid target). */
#define GLFW_ANGLE_NOT_AVAILABLE (-32768)
/** A delimited chunk longer than this [bytes] is dropped as a framing error. */
#define GLFW_MAX_CHUNK 256
/** type:u8 + seq:u16 + crc:u16: the shortest body. */
#define GLFW_MIN_BODY 5
/** Largest payload of this protocol version (SET_LIMITS). */
#define GLFW_MAX_PAYLOAD 72
/** Largest frame on the wire: payload + 8 (two delimiters, COBS byte, type, seq, CRC). */
#define GLFW_MAX_FRAME (GLFW_MAX_PAYLOAD + 8)

enum glfw_msg_type {
    GLFW_HELLO = 0x01,
    GLFW_HEARTBEAT = 0x02,
    GLFW_TARGETS = 0x03,
    GLFW_ARM = 0x10,
    GLFW_DISARM = 0x11,
    GLFW_ESTOP = 0x12,
    GLFW_CLEAR = 0x13,
    GLFW_CONFIGURE = 0x20,
    GLFW_SET_LIMITS = 0x21,
    GLFW_SET_REST = 0x22,
    GLFW_HELLO_REPLY = 0x81,
    GLFW_HEARTBEAT_REPLY = 0x82,
    GLFW_TELEMETRY = 0x83,
    GLFW_ACK = 0x84
};

enum glfw_state {
    GLFW_STATE_BOOT = 0,
    GLFW_STATE_IDLE = 1,
    GLFW_STATE_ARMED = 2,
    GLFW_STATE_HOLD = 3,
    GLFW_STATE_LIMP = 4,
    GLFW_STATE_ESTOP = 5,
    GLFW_STATE_FAULT = 6
};

/* TELEMETRY faults: events (reported once) and conditions (reported while they last). */
#define GLFW_FAULT_TARGET_CLAMPED 0x0001u
#define GLFW_FAULT_SPEED_LIMITED 0x0002u
#define GLFW_FAULT_RX_ERROR 0x0004u
#define GLFW_FAULT_LOW_BATTERY 0x0008u
#define GLFW_FAULT_OVER_TEMPERATURE 0x0010u
#define GLFW_FAULT_SERVO_ERROR 0x0020u
#define GLFW_FAULT_IMU_ERROR 0x0040u
#define GLFW_FAULT_WATCHDOG 0x0080u
/** Conditions that put the firmware into FAULT (torque off). */
#define GLFW_FAULT_STATE_CAUSES (GLFW_FAULT_OVER_TEMPERATURE | GLFW_FAULT_SERVO_ERROR)

/* TELEMETRY flags. */
#define GLFW_FLAG_TORQUE_ON 0x01u
#define GLFW_FLAG_IMU_VALID 0x02u
#define GLFW_FLAG_BATTERY_VALID 0x04u
#define GLFW_FLAG_LIMITS_SET 0x08u
#define GLFW_FLAG_REST_SET 0x10u
#define GLFW_FLAG_Q_ESTIMATED 0x20u

/* HELLO_REPLY capabilities. */
#define GLFW_CAP_IMU 0x01u
#define GLFW_CAP_BATTERY 0x02u
#define GLFW_CAP_POSITION_FEEDBACK 0x04u

enum glfw_code {
    GLFW_OK = 0,
    GLFW_UNKNOWN_TYPE = 1,
    GLFW_BAD_LENGTH = 2,
    GLFW_NO_HANDSHAKE = 3,
    GLFW_BAD_STATE = 4,
    GLFW_ESTOP_LATCHED = 5,
    GLFW_FAULT_ACTIVE = 6,
    GLFW_NOT_CONFIGURED = 7,
    GLFW_INVALID_VALUE = 8,
    GLFW_VERSION_MISMATCH = 9
};

/** Why a chunk from the host was rejected (every one counts in TELEMETRY rx_errors). */
enum glfw_reject {
    GLFW_REJECT_NONE = 0,
    GLFW_REJECT_COBS,          /**< the chunk is no valid COBS encoding */
    GLFW_REJECT_OVERSIZE,      /**< longer than GLFW_MAX_CHUNK bytes */
    GLFW_REJECT_SHORT,         /**< body shorter than GLFW_MIN_BODY bytes after decoding */
    GLFW_REJECT_CRC,           /**< CRC mismatch */
    GLFW_REJECT_UNKNOWN_TYPE,  /**< good CRC, type not in the table */
    GLFW_REJECT_BAD_LENGTH,    /**< good CRC, wrong payload size for its type */
    GLFW_REJECT_INVALID_VALUE, /**< good CRC, a value the protocol does not define */
    GLFW_REJECT_COUNT
};

/* ------------------------------------------------------------------ messages */

typedef struct {
    uint16_t version;
    uint8_t joint_count;
} glfw_hello;

typedef struct {
    uint32_t host_time_us;
} glfw_heartbeat;

/** TARGETS and SET_REST: 12 servo angles [wire counts of GLFW_ANGLE_LSB]. */
typedef struct {
    int16_t q[GLFW_NUM_JOINTS];
} glfw_angles;

typedef struct {
    uint16_t hold_timeout_ms;
    uint16_t limp_timeout_ms;
    uint16_t telemetry_rate_hz;
    uint16_t park_speed_mrad_s;
    uint16_t park_timeout_ms;
} glfw_configure;

typedef struct {
    int16_t lower[GLFW_NUM_JOINTS];
    int16_t upper[GLFW_NUM_JOINTS];
    uint16_t max_speed[GLFW_NUM_JOINTS]; /**< [mrad/s] */
} glfw_set_limits;

typedef struct {
    uint16_t version;
    uint8_t joint_count;
    uint8_t capabilities;
    uint8_t firmware_major;
    uint8_t firmware_minor;
    uint8_t state;
} glfw_hello_reply;

typedef struct {
    uint32_t host_time_us;
    uint32_t mcu_time_us;
} glfw_heartbeat_reply;

typedef struct {
    uint8_t state;
    uint8_t flags;
    uint16_t faults;
    uint16_t last_target_seq;
    uint32_t mcu_time_us;
    uint16_t battery_mv;
    uint16_t rx_errors;
    int16_t q[GLFW_NUM_JOINTS];
    int16_t imu_quat[4];
    int16_t imu_gyro[3];
    int16_t imu_accel[3];
} glfw_telemetry;

typedef struct {
    uint8_t acked_type;
    uint16_t acked_seq;
    uint8_t code;
} glfw_ack;

/** One message of either direction, with the sequence number of its frame. */
typedef struct {
    uint8_t type; /**< enum glfw_msg_type */
    uint16_t seq;
    union {
        glfw_hello hello;
        glfw_heartbeat heartbeat;
        glfw_angles targets; /**< TARGETS */
        glfw_angles rest;    /**< SET_REST */
        glfw_configure configure;
        glfw_set_limits limits;
        glfw_hello_reply hello_reply;
        glfw_heartbeat_reply heartbeat_reply;
        glfw_telemetry telemetry;
        glfw_ack ack;
    } u;
} glfw_message;

/** Payload size [bytes] of a message type, or -1 for a type not in the protocol. */
int glfw_payload_size(uint8_t type);

/** Serialise the payload of m (little-endian) into out (GLFW_MAX_PAYLOAD bytes); its size. */
size_t glfw_pack_payload(const glfw_message *m, uint8_t *out);

/**
 * Parse a payload of the given type into m (type set, seq untouched).
 * Returns GLFW_REJECT_NONE, or UNKNOWN_TYPE / BAD_LENGTH / INVALID_VALUE (an angle of -32768 in
 * TARGETS, SET_REST or SET_LIMITS, an undefined state in TELEMETRY).
 */
enum glfw_reject glfw_unpack_payload(uint8_t type, const uint8_t *payload, size_t n,
                                     glfw_message *m);

/** The wire bytes of m as one frame (0x00 COBS(body) 0x00) into out; 0 if cap is too small. */
size_t glfw_encode_frame(const glfw_message *m, uint8_t *out, size_t cap);

/** Angle [rad] to wire counts: round half away from zero, NaN -> -32768, saturated to
 *  +-32767 (telemetry never reports -32768 for a value it has). */
int16_t glfw_angle_to_counts(float rad);

/** Wire counts to an angle [rad]. */
float glfw_counts_to_angle(int16_t counts);

/* ------------------------------------------------------------------ framing */

/** CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor). */
uint16_t glfw_crc16(const uint8_t *data, size_t n);

/** COBS-encode n bytes into out (n + 1 + n / 254 bytes, none of them 0x00); its length. */
size_t glfw_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);

/** COBS-decode n bytes (no 0x00 among them) into out (capacity >= n).
 *  Returns the decoded length, or -1 if a code byte points past the end. */
int glfw_cobs_decode(const uint8_t *in, size_t n, uint8_t *out);

/** Turns a byte stream into frames: resynchronises at every 0x00, never yields a corrupt one. */
typedef struct {
    uint8_t chunk[GLFW_MAX_CHUNK];
    uint16_t len;
    uint8_t synced;     /**< a 0x00 was seen: bytes before the first one are ignored */
    uint8_t discarding; /**< the current chunk overflowed: skip to the next 0x00 */
} glfw_decoder;

/** Outcome of one completed chunk. */
typedef struct {
    enum glfw_reject reject; /**< GLFW_REJECT_NONE: msg holds a message */
    uint8_t has_header;      /**< the CRC was good: msg.type and msg.seq are the frame's */
    glfw_message msg;
} glfw_rx_frame;

void glfw_decoder_init(glfw_decoder *d);

/** Feed one byte. Returns 1 when a chunk completed or was dropped as oversize (out says
 *  which), 0 otherwise (empty chunks between delimiters yield nothing). */
int glfw_decoder_push(glfw_decoder *d, uint8_t byte, glfw_rx_frame *out);

/** Forget any partial chunk and wait for the next 0x00 (after discarding input). */
void glfw_decoder_resync(glfw_decoder *d);

/* ------------------------------------------------------------------ the firmware */

/** One IMU sample, body frame x forward, y left, z up. */
typedef struct {
    float quat_wxyz[4]; /**< orientation, world from body (unit quaternion) */
    float gyro_rad_s[3];
    float accel_m_s2[3]; /**< specific force: about +9.81 on z at rest */
} glfw_imu;

/**
 * The board: time and I/O. Optional functions may be NULL; their capability bit is then
 * clear (servo_read: the setpoint is reported with Q_ESTIMATED).
 */
typedef struct {
    void *ctx; /**< passed to every function */
    /** Microseconds since boot, wrapping at 2^32. */
    uint32_t (*micros)(void *ctx);
    /** Read up to cap bytes that have arrived, without waiting; the count (0: none). */
    size_t (*serial_read)(void *ctx, uint8_t *buf, size_t cap);
    /** Send bytes without blocking for long (a UART drops what it cannot take). */
    void (*serial_write)(void *ctx, const uint8_t *buf, size_t n);
    /** Optional: drop every received byte not read yet (after a stall), including any the
     *  driver holds in buffers serial_read cannot see yet; NULL: the core reads them away. */
    void (*serial_discard)(void *ctx);
    /** Command the 12 servos [rad, servo angles]; torque_on 0: remove torque (no pulses). */
    void (*servo_write)(void *ctx, const float q_rad[GLFW_NUM_JOINTS], int torque_on);
    /** Optional: measured servo angles [rad], NaN for one that does not answer; 0 on failure. */
    int (*servo_read)(void *ctx, float q_rad[GLFW_NUM_JOINTS]);
    /** Optional: one IMU sample; 0 if the IMU did not answer (condition IMU_ERROR). */
    int (*imu_read)(void *ctx, glfw_imu *out);
    /** Optional: battery voltage [mV]; 0 on failure. */
    int (*battery_read)(void *ctx, uint16_t *mv);
} glfw_hal;

/** Board settings fixed at build time. */
typedef struct {
    /** Servo angles [rad] assumed at boot when the servos cannot be read. */
    float boot_q_rad[GLFW_NUM_JOINTS];
    /** Below this battery voltage [mV] condition LOW_BATTERY is set; 0: never. */
    uint16_t low_battery_mv;
    /** Telemetry rate [Hz] until the host configures one (1..1000). */
    uint16_t default_telemetry_rate_hz;
} glfw_board;

/** Counters for debugging a board (not on the wire, except rx_errors). */
typedef struct {
    uint32_t rx_frames;       /**< frames accepted */
    uint32_t rx_errors;       /**< frames rejected, all reasons */
    uint32_t rejects[GLFW_REJECT_COUNT];
    uint32_t targets_applied;
    uint32_t targets_ignored;    /**< not ARMED/HOLD, or no handshake */
    uint32_t targets_duplicate;  /**< d = 0 */
    uint32_t targets_late;       /**< d >= 32768 */
    uint32_t stalls;             /**< loop gaps longer than hold_timeout */
    uint32_t bytes_discarded;    /**< receive backlog dropped after a stall */
    uint32_t frames_sent;
} glfw_stats;

/** All firmware state. Treat as opaque; use the functions below. */
typedef struct {
    const glfw_hal *hal;
    glfw_board board;
    uint8_t state;
    uint8_t handshake_ok;
    uint8_t torque;
    uint8_t parking;
    uint8_t limits_set;
    uint8_t rest_set;
    uint8_t has_last_target_seq;
    uint8_t loop_started;
    uint8_t first_target_seen; /**< a TARGETS frame was applied since the last ARM */
    uint16_t conditions;
    uint16_t events;
    uint16_t hold_ms, limp_ms, park_timeout_ms;
    float park_speed;               /**< [rad/s] */
    uint32_t telemetry_period_us;
    int16_t lower[GLFW_NUM_JOINTS]; /**< limits [wire counts] */
    int16_t upper[GLFW_NUM_JOINTS];
    float max_speed[GLFW_NUM_JOINTS]; /**< [rad/s] */
    float rest[GLFW_NUM_JOINTS];      /**< [rad] */
    float q[GLFW_NUM_JOINTS];         /**< measured (or estimated) [rad] */
    float setpoint[GLFW_NUM_JOINTS];  /**< commanded, after slew [rad] */
    float target[GLFW_NUM_JOINTS];    /**< last applied target, clamped [rad] */
    uint32_t last_target_us;
    uint32_t first_target_us;
    uint32_t hold_started_us;
    uint32_t park_started_us;
    uint32_t last_loop_us;
    uint32_t next_telemetry_us;
    uint16_t last_target_seq;
    uint16_t tx_seq;
    uint16_t battery_mv;
    uint8_t battery_valid;
    uint8_t imu_valid;
    glfw_imu imu;
    glfw_decoder decoder;
    glfw_stats stats;
} glfw_fw;

/** Boot: defaults, servos read (or boot_q_rad assumed), torque off, -> IDLE. */
void glfw_init(glfw_fw *fw, const glfw_hal *hal, const glfw_board *board);

/**
 * One loop iteration: the watchdog (first, with the current time: after a stall longer than
 * hold_timeout the receive backlog is discarded), then every frame that has arrived, the servo
 * slew, and TELEMETRY when due.
 */
void glfw_step(glfw_fw *fw);

/** Raise (active != 0) or clear fault condition bits; OVER_TEMPERATURE and SERVO_ERROR enter
 *  FAULT (torque off) unless in ESTOP. */
void glfw_set_condition(glfw_fw *fw, uint16_t bits, int active);

/** The firmware state (enum glfw_state). */
uint8_t glfw_get_state(const glfw_fw *fw);

/** 1 while the servos are driven. */
int glfw_torque_on(const glfw_fw *fw);

/** 1 and the time [us] of the first TARGETS frame applied since the last ARM, if there was one. */
int glfw_first_target_since_arm(const glfw_fw *fw, uint32_t *at_us);

/** The HELLO_REPLY capabilities this board has (from the optional HAL functions). */
uint8_t glfw_capabilities(const glfw_fw *fw);

#ifdef __cplusplus
}
#endif

#endif /* GAITLAB_FW_H */
