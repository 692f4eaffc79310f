/*
 * The board: pins, link, servo calibration. Edit this file for your robot; nothing else.
 *
 * Servo angles here are what gaitlab sends (its calibration file already mapped URDF joint
 * angles to servo angles): 0 rad is each servo's centre pulse. This table only maps a servo
 * angle to a pulse width, the servo's electrical side.
 */
#ifndef GAITLAB_BOARD_CONFIG_H
#define GAITLAB_BOARD_CONFIG_H

/* ---- link: UART0 through the board's USB-UART bridge (CP2102N, CH340) or USB-CDC ---- */
#define BOARD_BAUD 1000000
#define BOARD_RX_BUFFER 1024
#define BOARD_TX_BUFFER 1024

/* ---- I2C (ESP32 DevKit defaults) ---- */
#define BOARD_I2C_SDA 21
#define BOARD_I2C_SCL 22
#define BOARD_I2C_HZ 400000

/* ---- PCA9685 servo driver ---- */
#define PCA9685_ADDRESS 0x40
/* The chip's internal oscillator is not exactly 25 MHz (23-27 MHz seen): measure the pulse of
 * one channel with a scope or logic analyser and correct this value. */
#define PCA9685_OSC_HZ 25000000.0f
#define PCA9685_PWM_HZ 50.0f
/* Servo pulses are written at most this often [us] (a 50 Hz servo takes a new one every 20 ms;
 * writing faster only loads the I2C bus). */
#define SERVO_UPDATE_US 5000u

/* Per joint, in gaitlab's order: legs RF, LF, RH, LH; each abduction, hip, knee.
 *   channel    PCA9685 output 0..15
 *   centre_us  pulse at servo angle 0
 *   us_per_rad pulse change per radian (a 180-degree servo over 500..2500 us: 636.6)
 *   direction  +1 or -1 (mirrored mounting)
 *   min_us, max_us  mechanical end stops of this servo (pulses are clamped inside) */
typedef struct {
    unsigned char channel;
    float centre_us;
    float us_per_rad;
    signed char direction;
    float min_us, max_us;
} servo_calibration;

#define SERVO_CALIBRATION                                                                   \
    {                                                                                       \
        {0, 1500.0f, 636.6f, +1, 600.0f, 2400.0f},   /* RF abduction */                     \
        {1, 1500.0f, 636.6f, +1, 600.0f, 2400.0f},   /* RF hip */                           \
        {2, 1500.0f, 636.6f, +1, 600.0f, 2400.0f},   /* RF knee */                          \
        {4, 1500.0f, 636.6f, -1, 600.0f, 2400.0f},   /* LF abduction */                     \
        {5, 1500.0f, 636.6f, -1, 600.0f, 2400.0f},   /* LF hip */                           \
        {6, 1500.0f, 636.6f, -1, 600.0f, 2400.0f},   /* LF knee */                          \
        {8, 1500.0f, 636.6f, +1, 600.0f, 2400.0f},   /* RH abduction */                     \
        {9, 1500.0f, 636.6f, +1, 600.0f, 2400.0f},   /* RH hip */                           \
        {10, 1500.0f, 636.6f, +1, 600.0f, 2400.0f},  /* RH knee */                          \
        {12, 1500.0f, 636.6f, -1, 600.0f, 2400.0f},  /* LH abduction */                     \
        {13, 1500.0f, 636.6f, -1, 600.0f, 2400.0f},  /* LH hip */                           \
        {14, 1500.0f, 636.6f, -1, 600.0f, 2400.0f},  /* LH knee */                          \
    }

/* Servo angles [rad] the firmware assumes at power-up (hobby servos cannot be read): the pose
 * the robot is in when switched on, e.g. lying on its belly. Keep it there until ARM. */
#define BOOT_POSE {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0}

/* ---- optional MPU-6050-class IMU on the same I2C bus (comment out if absent) ---- */
#define BOARD_IMU_MPU6050 0x68
/* Body axes (x forward, y left, z up) from the chip's axes: body[i] = sign * chip[axis]. */
#define IMU_AXIS {0, 1, 2}
#define IMU_SIGN {+1, +1, +1}

/* ---- optional battery voltage on an ADC pin through a divider (comment out if absent) ---- */
#define BOARD_BATTERY_PIN 35
#define BATTERY_DIVIDER 4.0f   /* (R1 + R2) / R2, e.g. 30k over 10k */
#define LOW_BATTERY_MV 10080   /* 3S LiPo at 3.36 V per cell; 0: never */

#endif
