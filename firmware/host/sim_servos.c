#include "sim_servos.h"

void sim_servos_init(sim_servos *s, const float q[GLFW_NUM_JOINTS], uint32_t now_us)
{
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        s->q[i] = q[i];
        s->setpoint[i] = q[i];
    }
    s->torque = 0;
    s->updated_us = now_us;
}

void sim_servos_advance(sim_servos *s, uint32_t now_us)
{
    float dt = (float)(now_us - s->updated_us) * 1e-6f;
    s->updated_us = now_us;
    if (!s->torque || dt <= 0.0f) {
        return;
    }
    if (dt > 0.05f) {
        dt = 0.05f; /* after a stall of the host process, do not teleport */
    }
    /* Discretised first-order lag (no libm: dt / (tau + dt) instead of 1 - exp(-dt / tau)). */
    float alpha = dt / (SIM_SERVO_TIME_CONSTANT + dt);
    float max_step = SIM_SERVO_SPEED * dt;
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        float step = (s->setpoint[i] - s->q[i]) * alpha;
        if (step > max_step) {
            step = max_step;
        } else if (step < -max_step) {
            step = -max_step;
        }
        s->q[i] += step;
    }
}
