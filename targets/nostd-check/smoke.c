/* Host smoke test of the bare-metal entry point (run by .ci/run).
 * Links the host build of libsemradiff_nostd_check.a and checks that the
 * top-2 % filter of the 16 x 8 x 32 check cube keeps 81 bins whose int8
 * codes are positive (powers are non-negative; the largest maps to 127). */
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

size_t semradiff_nostd_check(uint8_t *out, size_t len);

/* The host's prebuilt `core` is compiled with unwinding and so references the
 * personality routine; the check crate aborts on panic, so it is never called. */
void rust_eh_personality(void) { abort(); }

int main(void) {
    int8_t codes[128] = {0};
    size_t kept = semradiff_nostd_check((uint8_t *)codes, sizeof codes);
    if (kept != 81) {
        fprintf(stderr, "semradiff_nostd_check returned %zu, expected 81\n", kept);
        return 1;
    }
    int max = 0;
    for (size_t i = 0; i < kept; i++) {
        if (codes[i] <= 0) {
            fprintf(stderr, "code %zu is %d, expected > 0\n", i, codes[i]);
            return 1;
        }
        if (codes[i] > max) max = codes[i];
    }
    if (max != 127) {
        fprintf(stderr, "largest code is %d, expected 127\n", max);
        return 1;
    }
    /* A second call reuses the static arena and must give the same answer. */
    if (semradiff_nostd_check(NULL, 0) != kept) {
        fprintf(stderr, "second call differs\n");
        return 1;
    }
    printf("semradiff_nostd_check: kept %zu bins, int8 codes in 1..=127\n", kept);
    return 0;
}
