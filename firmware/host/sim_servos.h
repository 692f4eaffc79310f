/*
 * Simulated hobby servos for the native host build: each shaft follows its setpoint with a
 * first-order lag capped at a top speed (the Python emulator's model), and stays where it is
 * without torque. They report their position (capability POSITION_FEEDBACK).
 */
#ifndef SIM_SERVOS_H
#define SIM_SERVOS_H

#include <stdint.h>

#include "gaitlab_fw.h"

/** Top speed [rad/s]: 0.15 s per 60 degrees, a typical digital servo. */
#define SIM_SERVO_SPEED 7.0f
/** Tracking time constant [s]. */
#define SIM_SERVO_TIME_CONSTANT 0.015f

typedef struct {
    float q[GLFW_NUM_JOINTS];        /**< shaft angles [rad] */
    float setpoint[GLFW_NUM_JOINTS]; /**< last command [rad] */
    int torque;
    uint32_t updated_us;
} sim_servos;

void sim_servos_init(sim_servos *s, const float q[GLFW_NUM_JOINTS], uint32_t now_us);

/** Move the shafts from the last update to now_us. */
void sim_servos_advance(sim_servos *s, uint32_t now_us);

#endif
