/*
 * gaitlab reference firmware for an ESP32 with a PCA9685 servo driver.
 *
 * Build with `make -C firmware sketch`, which puts this sketch and the portable core sources
 * into firmware/build/gaitlab_esp32/; open that folder in the Arduino IDE or run arduino-cli
 * (see firmware/README.md). Settings: board_config.h.
 *
 * Nothing moves before the host sends ARM: at power-up every PCA9685 output is off.
 */
#include "board_hal.h"
#include "gaitlab_fw.h"

static glfw_fw fw; /* all firmware state: about 800 bytes, allocated here, once */

void setup()
{
    glfw_board settings;
    const glfw_hal *hal = board_begin(&settings);
    glfw_init(&fw, hal, &settings);
}

void loop()
{
    glfw_step(&fw); /* watchdog, frames, slew, servos, telemetry; returns in well under 1 ms */
}
