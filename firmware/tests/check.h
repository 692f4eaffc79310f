/*
 * The unit tests' checks: CHECK(cond) counts and reports a failed condition with its place,
 * and the test run exits 1 if any failed. Shared by the core's test files.
 */
#ifndef GLFW_CHECK_H
#define GLFW_CHECK_H

#include <stdio.h>
#include <string.h>

#include "fake_board.h"
#include "fw_internal.h"

extern int check_failures, check_count;

#define CHECK(cond)                                                                     \
    do {                                                                                \
        check_count++;                                                                  \
        if (!(cond)) {                                                                  \
            check_failures++;                                                           \
            fprintf(stderr, "%s:%d: %s: check failed: %s\n", __FILE__, __LINE__, __func__, \
                    #cond);                                                             \
        }                                                                               \
    } while (0)

#define N GLFW_NUM_JOINTS

/* A zeroed message of this type. */
static inline glfw_message make(uint8_t type)
{
    glfw_message m;
    memset(&m, 0, sizeof m);
    m.type = type;
    return m;
}

void run_framing_tests(void);
void run_machine_tests(void);

#endif
