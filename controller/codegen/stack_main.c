/* Stack high-water harness for the generated library (hil/benchmarks/c_controller.py).
 * usage: tsc_stack STATES FRAMES N OUT
 *   STATES: N x 22 doubles (host order), FRAMES: N x 40 bytes (five TruckState frames)
 *   OUT: 3 doubles: bytes of a painted thread stack touched by a thread that does nothing (the
 *   thread's own start-up), by tsc_init + tsc_solve on every state, and by tsc_init + tsc_step
 *   on every frame set. The difference to the first is what the library's calls used.
 * The stack is a static buffer filled with a pattern (pthread_attr_setstack); after the thread
 * ends, the bytes below the deepest write still hold the pattern. A figure holds for these
 * states only: it is a measurement, not a bound. */
#define _POSIX_C_SOURCE 200809L
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "tsc.h"

#define STACK_BYTES (1u << 20)
#define PAINT 0xA5u

static tsc_ctx ctx;
static unsigned char stack_buf[STACK_BYTES] __attribute__((aligned(4096)));
static double *xs;
static uint8_t *frs;
static long n_states;

static void *nothing(void *arg) { return arg; }

static void *solve_all(void *arg)
{
    double u[4];
    long k;
    tsc_init(&ctx);
    for (k = 0; k < n_states; ++k) {
        tsc_solve(&ctx, &xs[22 * k], u);
    }
    return arg;
}

static void *step_all(void *arg)
{
    uint8_t cmd[8];
    long k;
    tsc_init(&ctx);
    for (k = 0; k < n_states; ++k) {
        tsc_step(&ctx, (const uint8_t(*)[8])&frs[40 * k], cmd);
    }
    return arg;
}

/* Bytes of the painted stack the thread running fn touched (the stack grows down). */
static double high_water(void *(*fn)(void *))
{
    pthread_attr_t attr;
    pthread_t th;
    size_t low = 0;
    memset(stack_buf, (int)PAINT, sizeof(stack_buf));
    if (pthread_attr_init(&attr) != 0 || pthread_attr_setstack(&attr, stack_buf, STACK_BYTES) != 0
        || pthread_create(&th, &attr, fn, NULL) != 0 || pthread_join(th, NULL) != 0) {
        fprintf(stderr, "tsc_stack: cannot run the thread\n");
        exit(1);
    }
    pthread_attr_destroy(&attr);
    while (low < STACK_BYTES && stack_buf[low] == PAINT) {
        ++low;
    }
    return (double)(STACK_BYTES - low);
}

int main(int argc, char **argv)
{
    FILE *fs, *ff, *fo;
    double out[3];
    if (argc != 5) {
        fprintf(stderr, "usage: %s STATES FRAMES N OUT\n", argv[0]);
        return 2;
    }
    n_states = atol(argv[3]);
    xs = (double *)malloc(sizeof(double) * 22u * (size_t)n_states);
    frs = (uint8_t *)malloc(40u * (size_t)n_states);
    fs = fopen(argv[1], "rb");
    ff = fopen(argv[2], "rb");
    if (!xs || !frs || !fs || !ff
        || fread(xs, sizeof(double) * 22u, (size_t)n_states, fs) != (size_t)n_states
        || fread(frs, 40u, (size_t)n_states, ff) != (size_t)n_states) {
        fprintf(stderr, "tsc_stack: cannot read inputs\n");
        return 1;
    }
    fclose(fs);
    fclose(ff);
    /* once on the main thread first: the dynamic linker's lazy binding of libm and libc
     * (a few kB of saved registers at the first call of each) is then not counted */
    solve_all(NULL);
    step_all(NULL);
    out[0] = high_water(nothing);
    out[1] = high_water(solve_all);
    out[2] = high_water(step_all);
    fo = fopen(argv[4], "wb");
    if (!fo || fwrite(out, sizeof(double), 3u, fo) != 3u) {
        fprintf(stderr, "tsc_stack: cannot write %s\n", argv[4]);
        return 1;
    }
    fclose(fo);
    free(xs);
    free(frs);
    return 0;
}
