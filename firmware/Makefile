# gaitlab reference firmware: build commands (CI and users run exactly these).
#
#   make -C firmware host    native build on a pseudo-terminal: build/gaitlab-fw-host
#   make -C firmware test    C unit tests of the core, run with the host compiler
#   make -C firmware codec   build/gaitlab-fw-codec: the core's encoder/decoder on stdin/stdout
#   make -C firmware arm     the core for a Cortex-M4F (arm-none-eabi-gcc), size printed
#   make -C firmware sketch  build/gaitlab_esp32/: the ESP32 sketch with the core copied in
#   make -C firmware clean
#
# Everything is written under build/ only.

CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
ARM_SIZE ?= arm-none-eabi-size
BUILD := build

CORE_SRC := core/framing.c core/messages.c core/machine.c core/loop.c
CORE_HDR := core/gaitlab_fw.h core/fw_internal.h

WARN := -Wall -Wextra -Werror -Wshadow -Wdouble-promotion -Wstrict-prototypes
# The core itself: plain C99, no OS headers (the X/Open define, for posix_openpt, is for the
# host shell only).
CFLAGS := -std=c99 $(WARN) -O2
HOST_CFLAGS := $(CFLAGS) -D_XOPEN_SOURCE=700

ARM_CFLAGS := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -ffreestanding -Os \
	-Wall -Wextra -Werror -Wshadow -Wdouble-promotion -std=c99 -ffunction-sections -fdata-sections
ARM_LDFLAGS := -nostdlib -nostartfiles -Wl,--gc-sections -T arm/cortex_m4.ld

.PHONY: all host test codec arm sketch clean

all: host codec test

host: $(BUILD)/gaitlab-fw-host

codec: $(BUILD)/gaitlab-fw-codec

$(BUILD):
	mkdir -p $(BUILD)

$(BUILD)/gaitlab-fw-host: $(CORE_SRC) $(CORE_HDR) host/main.c host/sim_servos.c host/sim_servos.h | $(BUILD)
	$(CC) $(CFLAGS) -Icore -c core/framing.c -o $(BUILD)/host_framing.o
	$(CC) $(CFLAGS) -Icore -c core/messages.c -o $(BUILD)/host_messages.o
	$(CC) $(CFLAGS) -Icore -c core/machine.c -o $(BUILD)/host_machine.o
	$(CC) $(CFLAGS) -Icore -c core/loop.c -o $(BUILD)/host_loop.o
	$(CC) $(HOST_CFLAGS) -Icore host/main.c host/sim_servos.c \
		$(BUILD)/host_framing.o $(BUILD)/host_messages.o $(BUILD)/host_machine.o \
		$(BUILD)/host_loop.o -o $@

$(BUILD)/gaitlab-fw-codec: $(CORE_SRC) $(CORE_HDR) tests/codec.c | $(BUILD)
	$(CC) $(CFLAGS) -Icore tests/codec.c $(CORE_SRC) -o $@

TEST_SRC := tests/test_core.c tests/test_framing.c tests/test_machine.c tests/fake_board.c
TEST_HDR := tests/check.h tests/fake_board.h

$(BUILD)/test_core: $(CORE_SRC) $(CORE_HDR) $(TEST_SRC) $(TEST_HDR) | $(BUILD)
	$(CC) $(CFLAGS) -Icore $(TEST_SRC) $(CORE_SRC) -o $@

test: $(BUILD)/test_core
	./$(BUILD)/test_core

# A linked Cortex-M4F image (vector table, startup, a stub board) to measure the core's size:
# flash = text + data, RAM = data + bss.
$(BUILD)/gaitlab-fw-cortex-m4.elf: $(CORE_SRC) $(CORE_HDR) arm/stub_board.c arm/cortex_m4.ld | $(BUILD)
	$(ARM_CC) $(ARM_CFLAGS) -Icore $(CORE_SRC) arm/stub_board.c $(ARM_LDFLAGS) -lgcc -o $@

arm: $(BUILD)/gaitlab-fw-cortex-m4.elf
	$(ARM_SIZE) $(BUILD)/gaitlab-fw-cortex-m4.elf
	@$(ARM_SIZE) $(BUILD)/gaitlab-fw-cortex-m4.elf | awk 'NR == 2 { \
		printf "flash %d bytes (text + data), RAM %d bytes (data + bss, without the stack)\n", \
		$$1 + $$2, $$2 + $$3 }'

# arduino-cli and the Arduino IDE compile every .c/.cpp file in the sketch folder: copy the
# core next to the sketch (a folder named like its .ino file).
sketch: | $(BUILD)
	rm -rf $(BUILD)/gaitlab_esp32
	mkdir -p $(BUILD)/gaitlab_esp32
	cp esp32/gaitlab_esp32/* $(BUILD)/gaitlab_esp32/
	cp $(CORE_SRC) $(CORE_HDR) $(BUILD)/gaitlab_esp32/
	@echo "sketch ready: $(BUILD)/gaitlab_esp32/gaitlab_esp32.ino"

clean:
	rm -rf $(BUILD)
