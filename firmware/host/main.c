/*
 * gaitlab-fw-host: the firmware core on a pseudo-terminal, with simulated servos.
 *
 * Prints the pty's slave path as the first line of stdout (as `gaitlab emulate` does), then
 * runs the firmware loop at 1 kHz (and at once when bytes arrive) until SIGTERM or SIGINT.
 * Connect gaitlab to the printed path. This is how CI runs the real firmware code.
 *
 * The slave end stays open here too, as in the Python emulator: when the host closes the
 * port and opens it again (a new `gaitlab serve`), the pty survives and reads never fail.
 */
#include <errno.h>
#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "gaitlab_fw.h"
#include "sim_servos.h"

#define TICK_US 1000u

typedef struct {
    int master;
    struct timespec t0;
    sim_servos servos;
    uint16_t battery_mv;
    unsigned long tx_dropped;
    int hung_up; /* the last read failed with EIO (no one has the slave open) */
} host_board;

typedef struct {
    double stall_s;
    uint16_t telemetry_rate;
    uint16_t battery_mv;
    int feedback;
    float pose[GLFW_NUM_JOINTS];
} options;

static volatile sig_atomic_t stop_requested;

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

/* ------------------------------------------------------------------ the HAL */

static uint32_t host_micros(void *ctx)
{
    host_board *b = ctx;
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    long long us = (long long)(t.tv_sec - b->t0.tv_sec) * 1000000LL +
                   (t.tv_nsec - b->t0.tv_nsec) / 1000;
    return (uint32_t)us;
}

static size_t host_read(void *ctx, uint8_t *buf, size_t cap)
{
    host_board *b = ctx;
    ssize_t n = read(b->master, buf, cap);
    b->hung_up = n < 0 && errno == EIO;
    return n > 0 ? (size_t)n : 0; /* EAGAIN: nothing yet; EIO: no one has the slave open */
}

static void host_write(void *ctx, const uint8_t *buf, size_t n)
{
    host_board *b = ctx;
    ssize_t done = write(b->master, buf, n);
    if (done < (ssize_t)n) { /* nobody reads (host gone or hung): a UART drops it too */
        b->tx_dropped += (unsigned long)(n - (done > 0 ? (size_t)done : 0));
    }
}

/* A pty holds input in more than one kernel buffer; read() sees only the first, so the
 * backlog is flushed from all of them (what "already waiting" means on a UART). */
static void host_discard(void *ctx)
{
    tcflush(((host_board *)ctx)->master, TCIFLUSH);
}

static void host_servo_write(void *ctx, const float q[GLFW_NUM_JOINTS], int torque_on)
{
    host_board *b = ctx;
    sim_servos_advance(&b->servos, host_micros(b));
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        b->servos.setpoint[i] = q[i];
    }
    b->servos.torque = torque_on;
}

static int host_servo_read(void *ctx, float q[GLFW_NUM_JOINTS])
{
    host_board *b = ctx;
    sim_servos_advance(&b->servos, host_micros(b));
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        q[i] = b->servos.q[i];
    }
    return 1;
}

static int host_battery_read(void *ctx, uint16_t *mv)
{
    *mv = ((host_board *)ctx)->battery_mv;
    return 1;
}

/* ------------------------------------------------------------------ options */

static void usage(FILE *out)
{
    fprintf(out,
            "usage: gaitlab-fw-host [--stall SECONDS] [--telemetry-rate HZ] [--battery-mv MV]\n"
            "                       [--no-feedback] [--initial-pose Q1,...,Q12]\n"
            "Create a pty, print its path as the first line of stdout, and run gaitlab's\n"
            "reference firmware core on it with simulated servos until SIGTERM or Ctrl-C.\n"
            "  --stall SECONDS       freeze the loop once for this long, 1 s after the first\n"
            "                        target applied after an ARM (fault injection)\n"
            "  --telemetry-rate HZ   telemetry rate until the host configures one (default 100)\n"
            "  --battery-mv MV       reported battery voltage in mV (default 12300; 0: none)\n"
            "  --no-feedback         servos without position feedback (q is the setpoint,\n"
            "                        flag Q_ESTIMATED)\n"
            "  --initial-pose Q,...  the 12 servo angles at boot [rad] (default all 0)\n");
}

static int fail(const char *what, const char *value)
{
    fprintf(stderr, "gaitlab-fw-host: %s: %s (see --help)\n", what, value);
    return 0;
}

static int parse_number(const char *s, double lo, double hi, double *out)
{
    char *end = NULL;
    errno = 0;
    double v = strtod(s, &end);
    if (errno != 0 || end == s || *end != '\0' || !(v >= lo && v <= hi)) {
        return 0;
    }
    *out = v;
    return 1;
}

static int parse_pose(const char *s, float pose[GLFW_NUM_JOINTS])
{
    const char *p = s;
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        char *end = NULL;
        errno = 0;
        double v = strtod(p, &end);
        if (errno != 0 || end == p || !(v >= -6.5 && v <= 6.5)) {
            return 0;
        }
        pose[i] = (float)v;
        if (i < GLFW_NUM_JOINTS - 1 && *end != ',') {
            return 0;
        }
        p = end + 1;
        if (i == GLFW_NUM_JOINTS - 1 && *end != '\0') {
            return 0;
        }
    }
    return 1;
}

/* 1: run, 0: bad option (reported), -1: --help. */
static int parse_options(int argc, char **argv, options *o)
{
    double v;
    o->stall_s = 0.0;
    o->telemetry_rate = 100;
    o->battery_mv = 12300;
    o->feedback = 1;
    for (int i = 0; i < GLFW_NUM_JOINTS; i++) {
        o->pose[i] = 0.0f;
    }
    for (int i = 1; i < argc; i++) {
        const char *arg = argv[i];
        const char *value = i + 1 < argc ? argv[i + 1] : NULL;
        if (strcmp(arg, "--help") == 0 || strcmp(arg, "-h") == 0) {
            return -1;
        } else if (strcmp(arg, "--no-feedback") == 0) {
            o->feedback = 0;
            continue;
        } else if (value == NULL) {
            return fail(strncmp(arg, "--", 2) == 0 ? "missing value for" : "unknown argument",
                        arg);
        } else if (strcmp(arg, "--stall") == 0) {
            if (!parse_number(value, 0.0, 3600.0, &v)) {
                return fail("--stall: expected seconds in [0, 3600], got", value);
            }
            o->stall_s = v;
        } else if (strcmp(arg, "--telemetry-rate") == 0) {
            if (!parse_number(value, 1.0, 1000.0, &v) || v != (double)(int)v) {
                return fail("--telemetry-rate: expected an integer in [1, 1000] Hz, got", value);
            }
            o->telemetry_rate = (uint16_t)v;
        } else if (strcmp(arg, "--battery-mv") == 0) {
            if (!parse_number(value, 0.0, 65535.0, &v) || v != (double)(int)v) {
                return fail("--battery-mv: expected an integer in [0, 65535] mV, got", value);
            }
            o->battery_mv = (uint16_t)v;
        } else if (strcmp(arg, "--initial-pose") == 0) {
            if (!parse_pose(value, o->pose)) {
                return fail("--initial-pose: expected 12 comma-separated angles in "
                            "[-6.5, 6.5] rad, got", value);
            }
        } else {
            return fail("unknown argument", arg);
        }
        i++;
    }
    return 1;
}

/* ------------------------------------------------------------------ the pty */

static int make_raw(int fd)
{
    struct termios t;
    if (tcgetattr(fd, &t) != 0) {
        return -1;
    }
    /* What cfmakeraw does (not POSIX): no echo, no line editing, no newline rewriting. */
    t.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR | ICRNL | IXON);
    t.c_oflag &= ~(tcflag_t)OPOST;
    t.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
    t.c_cflag &= ~(tcflag_t)(CSIZE | PARENB);
    t.c_cflag |= CS8;
    t.c_cc[VMIN] = 1;
    t.c_cc[VTIME] = 0;
    return tcsetattr(fd, TCSANOW, &t);
}

static int open_pty(int *master, int *slave, const char **path)
{
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) != 0 || unlockpt(m) != 0 || (*path = ptsname(m)) == NULL) {
        return -1;
    }
    int s = open(*path, O_RDWR | O_NOCTTY);
    if (s < 0 || make_raw(s) != 0 || make_raw(m) != 0) {
        return -1;
    }
    int flags = fcntl(m, F_GETFL);
    if (flags < 0 || fcntl(m, F_SETFL, flags | O_NONBLOCK) != 0) {
        return -1;
    }
    *master = m;
    *slave = s;
    return 0;
}

static void sleep_seconds(double seconds)
{
    struct timespec t;
    t.tv_sec = (time_t)seconds;
    t.tv_nsec = (long)((seconds - (double)t.tv_sec) * 1e9);
    while (nanosleep(&t, &t) != 0 && errno == EINTR && !stop_requested) {
    }
}

/* ------------------------------------------------------------------ main */

static glfw_fw fw;
static host_board board;

int main(int argc, char **argv)
{
    options opt;
    int parsed = parse_options(argc, argv, &opt);
    if (parsed < 0) {
        usage(stdout);
        return 0;
    }
    if (parsed == 0) {
        return 2; /* the one-line error is printed */
    }
    int slave = -1;
    const char *path = NULL;
    if (open_pty(&board.master, &slave, &path) != 0) {
        fprintf(stderr, "gaitlab-fw-host: cannot create a pseudo-terminal: %s\n",
                strerror(errno));
        return 1;
    }
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);

    clock_gettime(CLOCK_MONOTONIC, &board.t0);
    board.battery_mv = opt.battery_mv;
    sim_servos_init(&board.servos, opt.pose, 0);
    glfw_hal hal = {.ctx = &board,
                    .micros = host_micros,
                    .serial_read = host_read,
                    .serial_write = host_write,
                    .serial_discard = host_discard,
                    .servo_write = host_servo_write,
                    .servo_read = opt.feedback ? host_servo_read : NULL,
                    .battery_read = opt.battery_mv ? host_battery_read : NULL};
    glfw_board settings;
    memset(&settings, 0, sizeof settings);
    memcpy(settings.boot_q_rad, opt.pose, sizeof settings.boot_q_rad);
    settings.low_battery_mv = 10080; /* 3S LiPo: 3.36 V per cell */
    settings.default_telemetry_rate_hz = opt.telemetry_rate;
    glfw_init(&fw, &hal, &settings);

    printf("%s\n", path);
    fflush(stdout);
    fprintf(stderr,
            "gaitlab-fw-host: reference firmware %u.%u (protocol %u, C core) on %s; "
            "Ctrl-C to stop\n",
            GLFW_FIRMWARE_MAJOR, GLFW_FIRMWARE_MINOR, GLFW_PROTOCOL_VERSION, path);

    int stall_done = opt.stall_s <= 0.0;
    uint32_t next_tick = host_micros(&board);
    while (!stop_requested) {
        uint32_t now = host_micros(&board);
        int32_t wait_us = (int32_t)(next_tick - now);
        if (wait_us > 0 && board.hung_up) {
            sleep_seconds((double)wait_us * 1e-6); /* the master would read as ready forever */
        } else if (wait_us > 0) {
            fd_set readable;
            FD_ZERO(&readable);
            FD_SET(board.master, &readable);
            struct timeval tv = {0, (suseconds_t)wait_us};
            /* Wake on input (answers within microseconds) or at the next tick. */
            if (select(board.master + 1, &readable, NULL, NULL, &tv) < 0 && errno != EINTR) {
                break;
            }
        }
        glfw_step(&fw);
        now = host_micros(&board);
        if ((int32_t)(now - next_tick) >= 0) {
            next_tick += TICK_US;
            if ((int32_t)(now - next_tick) > (int32_t)(5 * TICK_US)) {
                next_tick = now + TICK_US; /* fell behind (machine busy): no catch-up burst */
            }
        }
        uint32_t first;
        if (!stall_done && glfw_first_target_since_arm(&fw, &first) && now - first >= 1000000u) {
            fprintf(stderr, "gaitlab-fw-host: stalling the loop for %g s\n", opt.stall_s);
            sleep_seconds(opt.stall_s);
            stall_done = 1;
        }
    }
    const glfw_stats *s = &fw.stats;
    fprintf(stderr,
            "gaitlab-fw-host: stopped: %lu frames in, %lu out, %lu targets applied, "
            "%lu rx errors, %lu bytes discarded after stalls, %lu bytes not sent\n",
            (unsigned long)s->rx_frames, (unsigned long)s->frames_sent,
            (unsigned long)s->targets_applied, (unsigned long)s->rx_errors,
            (unsigned long)s->bytes_discarded, board.tx_dropped);
    close(slave);
    close(board.master);
    return 0;
}
