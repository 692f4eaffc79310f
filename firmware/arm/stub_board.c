/*
 * A minimal Cortex-M4F image around the firmware core: vector table, startup (copy .data,
 * zero .bss, enable the FPU) and a stub board (a free-running counter for micros(), no serial
 * input, servo commands stored). It proves the core builds freestanding and links without a C
 * library, and gives its size; it is not a board port.
 */
#include "gaitlab_fw.h"

extern uint32_t _data_start, _data_end, _data_load, _bss_start, _bss_end, _stack_top;

void reset_handler(void);
void *memset(void *dst, int c, size_t n);
void *memcpy(void *dst, const void *src, size_t n);

/* GCC may emit calls to these even with -ffreestanding (struct copies). */
void *memset(void *dst, int c, size_t n)
{
    unsigned char *d = dst;
    while (n--) {
        *d++ = (unsigned char)c;
    }
    return dst;
}

void *memcpy(void *dst, const void *src, size_t n)
{
    unsigned char *d = dst;
    const unsigned char *s = src;
    while (n--) {
        *d++ = *s++;
    }
    return dst;
}

static volatile uint32_t ticks;
static float servo_out[GLFW_NUM_JOINTS];
static volatile int torque_out;

static uint32_t stub_micros(void *ctx)
{
    (void)ctx;
    return ticks += 1000u;
}

static size_t stub_read(void *ctx, uint8_t *buf, size_t cap)
{
    (void)ctx;
    (void)buf;
    (void)cap;
    return 0;
}

static void stub_write(void *ctx, const uint8_t *buf, size_t n)
{
    (void)ctx;
    while (n--) {
        ticks += *buf++; /* keep the bytes observable */
    }
}

static void stub_servo_write(void *ctx, const float q[GLFW_NUM_JOINTS], int torque_on)
{
    (void)ctx;
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        servo_out[i] = q[i];
    }
    torque_out = torque_on;
}

static const glfw_hal hal = {.micros = stub_micros,
                             .serial_read = stub_read,
                             .serial_write = stub_write,
                             .servo_write = stub_servo_write};
static glfw_fw fw;

static void main_loop(void)
{
    glfw_board board = {{0.0f}, 0, 100};
    glfw_init(&fw, &hal, &board);
    for (;;) {
        glfw_step(&fw);
    }
}

void reset_handler(void)
{
    uint32_t *src = &_data_load;
    for (uint32_t *dst = &_data_start; dst < &_data_end;) {
        *dst++ = *src++;
    }
    for (uint32_t *dst = &_bss_start; dst < &_bss_end;) {
        *dst++ = 0;
    }
    /* CPACR: full access to coprocessors 10 and 11 (the FPU) before any float instruction. */
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20;
    main_loop();
}

__attribute__((section(".vectors"), used)) static void *const vectors[2] = {
    &_stack_top,
    (void *)reset_handler,
};
