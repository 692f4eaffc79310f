/*
 * ESP32 board layer (see board_hal.h). Servos: a pulse of centre + direction * us_per_rad * q
 * microseconds, clamped to the servo's end stops, on a PCA9685 at 50 Hz; "torque off" is no
 * pulse at all (the PCA9685's full-off bit), which leaves a hobby servo unpowered.
 */
#include <Arduino.h>
#include <Wire.h>
#include <math.h>

#include "board_config.h"
#include "board_hal.h"

static const servo_calibration servos[GLFW_NUM_JOINTS] = SERVO_CALIBRATION;
static const float boot_pose[GLFW_NUM_JOINTS] = BOOT_POSE;

/* ------------------------------------------------------------------ PCA9685 */

#define PCA9685_MODE1 0x00
#define PCA9685_MODE2 0x01
#define PCA9685_LED0 0x06
#define PCA9685_ALL_LED_OFF_H 0xFD
#define PCA9685_PRESCALE 0xFE

static float us_per_count;     /* one PCA9685 count [us] at the chosen prescaler */
static uint32_t last_servo_us; /* when pulses were last written */
static int outputs_on;         /* pulses are being sent */

static void pca_write(uint8_t reg, uint8_t value)
{
    Wire.beginTransmission(PCA9685_ADDRESS);
    Wire.write(reg);
    Wire.write(value);
    Wire.endTransmission();
}

static void pca_begin(void)
{
    float prescale = roundf(PCA9685_OSC_HZ / (4096.0f * PCA9685_PWM_HZ)) - 1.0f;
    us_per_count = 1e6f * (prescale + 1.0f) / PCA9685_OSC_HZ;
    pca_write(PCA9685_ALL_LED_OFF_H, 0x10); /* every output full off: nothing moves */
    pca_write(PCA9685_MODE1, 0x30);         /* sleep (to set the prescaler), auto-increment */
    pca_write(PCA9685_PRESCALE, (uint8_t)prescale);
    pca_write(PCA9685_MODE1, 0x20); /* wake */
    delay(1);                       /* oscillator start-up: 500 us */
    pca_write(PCA9685_MODE1, 0xA0); /* restart, auto-increment */
    pca_write(PCA9685_MODE2, 0x04); /* totem-pole outputs */
    outputs_on = 0;
}

static void pca_pulse(uint8_t channel, uint16_t counts)
{
    Wire.beginTransmission(PCA9685_ADDRESS);
    Wire.write(PCA9685_LED0 + 4 * channel);
    Wire.write(0); /* on at count 0 */
    Wire.write(0);
    Wire.write(counts & 0xFF); /* off at count */
    Wire.write((counts >> 8) & 0x0F);
    Wire.endTransmission();
}

static void board_servo_write(void *ctx, const float q[GLFW_NUM_JOINTS], int torque_on)
{
    (void)ctx;
    uint32_t now = micros();
    if (!torque_on) {
        if (outputs_on) {
            pca_write(PCA9685_ALL_LED_OFF_H, 0x10); /* torque off at once */
            outputs_on = 0;
        }
        return;
    }
    if (outputs_on && now - last_servo_us < SERVO_UPDATE_US) {
        return; /* the servo would not see a faster update; keep the bus free */
    }
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        const servo_calibration *s = &servos[i];
        float us = s->centre_us + (float)s->direction * s->us_per_rad * q[i];
        us = us < s->min_us ? s->min_us : (us > s->max_us ? s->max_us : us);
        /* Writing the channel's OFF_H also clears its full-off bit: its pulses start. */
        pca_pulse(s->channel, (uint16_t)(us / us_per_count + 0.5f));
    }
    outputs_on = 1;
    last_servo_us = now;
}

/* ------------------------------------------------------------------ serial */

static uint32_t board_micros(void *ctx)
{
    (void)ctx;
    return (uint32_t)micros();
}

static size_t board_read(void *ctx, uint8_t *buf, size_t cap)
{
    (void)ctx;
    size_t n = 0;
    while (n < cap && Serial.available() > 0) {
        buf[n++] = (uint8_t)Serial.read();
    }
    return n;
}

static void board_write(void *ctx, const uint8_t *buf, size_t n)
{
    (void)ctx;
    /* The core writes one frame per call: drop it whole when the buffer is full (the host
     * then sees one frame missing, not a corrupt one). */
    if ((size_t)Serial.availableForWrite() >= n) {
        Serial.write(buf, n);
    }
}

/* ------------------------------------------------------------------ IMU (MPU-6050) */

#ifdef BOARD_IMU_MPU6050
static float quat[4] = {1.0f, 0.0f, 0.0f, 0.0f}; /* w, x, y, z: world from body */
static uint32_t imu_last_us;
static const int imu_axis[3] = IMU_AXIS;
static const int imu_sign[3] = IMU_SIGN;

static void imu_begin(void)
{
    const uint8_t regs[][2] = {
        {0x6B, 0x01}, /* PWR_MGMT_1: awake, PLL on the x gyro */
        {0x1A, 0x03}, /* CONFIG: 44 Hz low-pass */
        {0x1B, 0x08}, /* GYRO_CONFIG: +-500 deg/s, 65.5 LSB per deg/s */
        {0x1C, 0x08}, /* ACCEL_CONFIG: +-4 g, 8192 LSB per g */
    };
    for (auto &reg : regs) {
        Wire.beginTransmission(BOARD_IMU_MPU6050);
        Wire.write(reg[0]);
        Wire.write(reg[1]);
        Wire.endTransmission();
    }
    imu_last_us = micros();
}

/* Mahony's filter, proportional term only: the gyro integrates the orientation, gravity in
 * the accelerometer corrects its tilt (yaw drifts: there is no magnetometer). */
static void imu_fuse(const float g_in[3], const float a[3], float dt)
{
    float g[3] = {g_in[0], g_in[1], g_in[2]};
    float w = quat[0], x = quat[1], y = quat[2], z = quat[3];
    float norm = sqrtf(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
    if (norm > 0.5f * 9.81f && norm < 1.5f * 9.81f) { /* only when not accelerating hard */
        float ax = a[0] / norm, ay = a[1] / norm, az = a[2] / norm;
        float vx = 2.0f * (x * z - w * y), vy = 2.0f * (w * x + y * z);
        float vz = w * w - x * x - y * y + z * z; /* "up" in the body frame */
        const float kp = 1.0f;
        g[0] += kp * (ay * vz - az * vy);
        g[1] += kp * (az * vx - ax * vz);
        g[2] += kp * (ax * vy - ay * vx);
    }
    float h = 0.5f * dt;
    quat[0] = w + h * (-x * g[0] - y * g[1] - z * g[2]);
    quat[1] = x + h * (w * g[0] + y * g[2] - z * g[1]);
    quat[2] = y + h * (w * g[1] - x * g[2] + z * g[0]);
    quat[3] = z + h * (w * g[2] + x * g[1] - y * g[0]);
    norm = sqrtf(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]);
    for (int i = 0; i < 4; i++) {
        quat[i] /= norm;
    }
}

static int board_imu_read(void *ctx, glfw_imu *out)
{
    (void)ctx;
    Wire.beginTransmission(BOARD_IMU_MPU6050);
    Wire.write(0x3B); /* ACCEL_XOUT_H: accel x y z, temperature, gyro x y z, big-endian */
    if (Wire.endTransmission(false) != 0 || Wire.requestFrom(BOARD_IMU_MPU6050, 14) != 14) {
        return 0;
    }
    int16_t raw[7];
    for (int i = 0; i < 7; i++) {
        uint8_t hi = Wire.read();
        raw[i] = (int16_t)((hi << 8) | Wire.read());
    }
    float chip_a[3], chip_g[3];
    for (int i = 0; i < 3; i++) {
        chip_a[i] = (float)raw[i] * (9.80665f / 8192.0f);
        chip_g[i] = (float)raw[4 + i] * (0.01745329f / 65.5f);
    }
    for (int i = 0; i < 3; i++) {
        out->accel_m_s2[i] = (float)imu_sign[i] * chip_a[imu_axis[i]];
        out->gyro_rad_s[i] = (float)imu_sign[i] * chip_g[imu_axis[i]];
    }
    uint32_t now = micros();
    float dt = (float)(now - imu_last_us) * 1e-6f;
    imu_last_us = now;
    if (dt > 0.0f && dt < 0.1f) {
        imu_fuse(out->gyro_rad_s, out->accel_m_s2, dt);
    }
    for (int i = 0; i < 4; i++) {
        out->quat_wxyz[i] = quat[i];
    }
    return 1;
}
#endif

/* ------------------------------------------------------------------ battery */

#ifdef BOARD_BATTERY_PIN
static int board_battery_read(void *ctx, uint16_t *mv)
{
    (void)ctx;
    uint32_t pin_mv = analogReadMilliVolts(BOARD_BATTERY_PIN);
    *mv = (uint16_t)((float)pin_mv * BATTERY_DIVIDER);
    return 1;
}
#endif

/* ------------------------------------------------------------------ the HAL */

static glfw_hal hal;

const glfw_hal *board_begin(glfw_board *settings)
{
    Serial.setRxBufferSize(BOARD_RX_BUFFER);
    Serial.setTxBufferSize(BOARD_TX_BUFFER); /* else only the 128-byte FIFO: bursts would drop */
    Serial.begin(BOARD_BAUD);
    Wire.begin(BOARD_I2C_SDA, BOARD_I2C_SCL, BOARD_I2C_HZ);
    pca_begin();
    hal.ctx = NULL;
    hal.micros = board_micros;
    hal.serial_read = board_read;
    hal.serial_write = board_write;
    hal.serial_discard = NULL; /* reading the driver's buffer empty is enough on a UART */
    hal.servo_write = board_servo_write;
    hal.servo_read = NULL; /* hobby servos: telemetry reports the setpoint (Q_ESTIMATED) */
    hal.imu_read = NULL;
    hal.battery_read = NULL;
#ifdef BOARD_IMU_MPU6050
    imu_begin();
    hal.imu_read = board_imu_read;
#endif
#ifdef BOARD_BATTERY_PIN
    hal.battery_read = board_battery_read;
    settings->low_battery_mv = LOW_BATTERY_MV;
#else
    settings->low_battery_mv = 0;
#endif
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        settings->boot_q_rad[i] = boot_pose[i];
    }
    settings->default_telemetry_rate_hz = 100;
    return &hal;
}
