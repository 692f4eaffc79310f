/*
 * Functions shared between the core's source files (not part of the board API).
 */
#ifndef GAITLAB_FW_INTERNAL_H
#define GAITLAB_FW_INTERNAL_H

#include "gaitlab_fw.h"

/** 1/300 s [s]: the smallest dt of the speed-limit check (section 5.3). */
#define GLFW_MIN_TARGET_DT (1.0f / 300.0f)
/** The speed-limit check flags a target that moved more than this x max_speed x dt. */
#define GLFW_SPEED_CHECK_SLACK 2.0f
/** Parking is done when every joint is within this [rad] of the rest pose. */
#define GLFW_PARK_TOLERANCE 0.01f
/** The slew of one loop iteration uses at most this dt [us] (a slow iteration never jumps). */
#define GLFW_MAX_CONTROL_DT_US 50000u
/** At most this many bytes [bytes] are read per loop iteration (1 Mbaud brings 100 per ms). */
#define GLFW_RX_BUDGET 1024u
/** After a stall, at most this many waiting bytes are discarded (bounds the loop). */
#define GLFW_DISCARD_MAX 65536u

/** Encode and send one message, with the next sequence number. */
void glfw__send(glfw_fw *fw, glfw_message *m);

/** Act on one completed chunk from the host (a frame or a rejection). */
void glfw__handle(glfw_fw *fw, const glfw_rx_frame *rx, uint32_t now);

/** Enter parking (torque on, towards the rest pose) or remove torque at once. */
void glfw__start_parking(glfw_fw *fw, uint32_t now);

void glfw__torque_off(glfw_fw *fw);

/** v / lsb rounded half away from zero, saturated to +-32767 (a wire int16). */
int16_t glfw__scale(float v, float lsb);

#endif
