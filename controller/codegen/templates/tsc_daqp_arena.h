/* Forced into every DAQP translation unit (-include): its malloc, calloc and free go to the
 * arena of the set-up in progress (tsc_daqp.c), so the library uses no heap. */
#ifndef TSC_DAQP_ARENA_H
#define TSC_DAQP_ARENA_H

#include <stdlib.h>

void *tsc_arena_malloc(size_t size);
void *tsc_arena_calloc(size_t count, size_t size);
void tsc_arena_free(void *ptr);

#define malloc(size) tsc_arena_malloc(size)
#define calloc(count, size) tsc_arena_calloc((count), (size))
#define free(ptr) tsc_arena_free(ptr)

#endif /* TSC_DAQP_ARENA_H */
