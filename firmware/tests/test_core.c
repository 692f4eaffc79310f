/*
 * Unit tests of the firmware core: runs every test file's tests. Exit status 0 only if every
 * check passes.
 */
#include "check.h"

int check_failures, check_count;

int main(void)
{
    run_framing_tests();
    run_machine_tests();
    if (check_failures) {
        fprintf(stderr, "firmware core: %d of %d checks failed\n", check_failures, check_count);
        return 1;
    }
    printf("firmware core: all %d checks passed\n", check_count);
    return 0;
}
