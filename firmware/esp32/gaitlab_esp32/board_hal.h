/*
 * The ESP32 + PCA9685 board layer: the glfw_hal functions of the firmware core for an ESP32
 * with 12 hobby servos on a PCA9685 (I2C), an optional MPU-6050 and an optional battery divider.
 * Settings in board_config.h.
 */
#ifndef GAITLAB_BOARD_HAL_H
#define GAITLAB_BOARD_HAL_H

#include "gaitlab_fw.h"

/* Start the serial link, I2C, the PCA9685 (all outputs off) and the IMU; fill the board
 * settings; return the HAL to give glfw_init(). */
const glfw_hal *board_begin(glfw_board *settings);

#endif
