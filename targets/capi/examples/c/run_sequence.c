/*
 * run_sequence.c: a semradiff model on a recorded sequence, in C99.
 *
 *   run_sequence MODEL DIR OUTDIR [SEED] [SAMPLER]
 *
 * Opens MODEL (`.srb` blob or f32 safetensors), reads DIR/000000.npy,
 * DIR/000001.npy, ... (one radar cube per frame, up to the first missing
 * number) and DIR/poses.tum (one pose per cube), pushes and infers every
 * frame and writes OUTDIR/NNNNNN.ply (OUTDIR must exist): byte for byte
 * what `semradiff run --model MODEL --seed SEED [--sampler SAMPLER]`
 * writes for the same frames. SEED defaults to 0, SAMPLER to the model's
 * own (`cd`, `cd:N`, `cd:S1,S2,...`, `edm:N`). One line per frame goes to
 * stdout; exit status 0 on success, 1 on any error (with
 * semradiff_last_error()'s message). Everything allocated is freed.
 *
 * `semradiff dataset export --data SEQDIR --out DIR` writes DIR from a
 * simulated sequence.
 */
#define _POSIX_C_SOURCE 200112L /* posix_memalign, where C11's aligned_alloc is not there */

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <semradiff.h>

#include "sequence_io.h"

/* Room for a file path, bytes. */
#define PATH_BYTES 4096

/* A 64-byte aligned block of at least `bytes` bytes (free() it), or NULL. */
static void *alloc_arena(size_t bytes) {
    size_t rounded = (bytes + 63) / 64 * 64; /* aligned_alloc wants a multiple of the alignment */
#if defined(__STDC_VERSION__) && __STDC_VERSION__ >= 201112L
    return aligned_alloc(64, rounded == 0 ? 64 : rounded);
#else
    void *block = NULL;
    return posix_memalign(&block, 64, rounded == 0 ? 64 : rounded) == 0 ? block : NULL;
#endif
}

/* Prints the failed call, its status and the library's message; returns 1. */
static int api_error(const char *what, semradiff_status status) {
    fprintf(stderr, "error: %s: %s: %s\n", what, semradiff_status_name(status), semradiff_last_error());
    return 1;
}

/* A decimal u64 with nothing after it. */
static int parse_seed(const char *text, unsigned long long *seed) {
    char *end;
    if (text[0] < '0' || text[0] > '9') {
        return -1;
    }
    errno = 0;
    *seed = strtoull(text, &end, 10);
    return errno == 0 && *end == '\0' ? 0 : -1;
}

/* The N of `edm:N` (Heun steps, the arena is sized for them), else 0. */
static unsigned long edm_steps(const char *sampler) {
    char *end;
    unsigned long n;
    if (sampler == NULL || strncmp(sampler, "edm:", 4) != 0 || sampler[4] < '0' || sampler[4] > '9') {
        return 0;
    }
    n = strtoul(sampler + 4, &end, 10);
    return *end == '\0' && n <= 0xffffffffUL ? n : 0;
}

/* Everything main owns; freed by release(). */
typedef struct run_state {
    semradiff_model *model;
    semradiff_pipeline *pipeline;
    void *arena;
    float *cube;
    semradiff_pose *poses;
} run_state;

static void release(run_state *s) {
    semradiff_pipeline_destroy(s->pipeline); /* before its arena and model */
    free(s->arena);
    semradiff_model_close(s->model);
    free(s->cube);
    free(s->poses);
}

/* The whole run; returns the exit status. */
static int run(run_state *s, const char *model_path, const char *dir, const char *out_dir, unsigned long long seed,
               const char *sampler) {
    char path[PATH_BYTES], err[SEQUENCE_IO_ERROR_BYTES];
    semradiff_cube_shape shape;
    semradiff_limits limits;
    semradiff_status st;
    size_t arena_bytes, cube_len, pose_count, frame;
    unsigned long steps = edm_steps(sampler);

    /* 1. The model, and a pipeline in an arena of our own. */
    if ((st = semradiff_model_open_path(model_path, &s->model)) != SEMRADIFF_OK) {
        return api_error(model_path, st);
    }
    if ((st = semradiff_model_cube_shape(s->model, &shape)) != SEMRADIFF_OK) {
        return api_error("semradiff_model_cube_shape", st);
    }
    if ((st = semradiff_model_default_limits(s->model, &limits)) != SEMRADIFF_OK) {
        return api_error("semradiff_model_default_limits", st);
    }
    limits.threads = 1; /* any thread count gives the same bits */
    if (steps > limits.max_edm_steps) {
        limits.max_edm_steps = (uint32_t)steps;
    }
    if ((st = semradiff_pipeline_arena_bytes(s->model, &limits, &arena_bytes)) != SEMRADIFF_OK) {
        return api_error("semradiff_pipeline_arena_bytes", st);
    }
    s->arena = alloc_arena(arena_bytes);
    if (s->arena == NULL) {
        fprintf(stderr, "error: cannot allocate the arena of %lu bytes\n", (unsigned long)arena_bytes);
        return 1;
    }
    st = semradiff_pipeline_create(s->model, &limits, s->arena, arena_bytes, &s->pipeline);
    if (st != SEMRADIFF_OK) {
        return api_error("semradiff_pipeline_create", st);
    }

    /* 2. The poses, and one cube buffer reused for every frame. */
    if (snprintf(path, sizeof path, "%s/poses.tum", dir) >= (int)sizeof path) {
        fprintf(stderr, "error: %s: path too long\n", dir);
        return 1;
    }
    if (tum_read(path, &s->poses, &pose_count, err, sizeof err) != 0) {
        fprintf(stderr, "error: %s\n", err);
        return 1;
    }
    cube_len = (size_t)shape.range_bins * shape.elevation_bins * shape.azimuth_bins;
    s->cube = (float *)malloc(cube_len * sizeof(float));
    if (s->cube == NULL) {
        fprintf(stderr, "error: cannot allocate a cube of %lu floats\n", (unsigned long)cube_len);
        return 1;
    }

    /* 3. Every frame: push, infer, write the points. */
    for (frame = 0;; frame++) {
        semradiff_stats stats;
        const semradiff_point *points;
        size_t count;
        FILE *probe;
        if (snprintf(path, sizeof path, "%s/%06lu.npy", dir, (unsigned long)frame) >= (int)sizeof path) {
            fprintf(stderr, "error: %s: path too long\n", dir);
            return 1;
        }
        errno = 0;
        probe = fopen(path, "rb");
        if (probe == NULL) {
            if (errno == ENOENT && frame > 0) {
                break; /* the end of the sequence */
            }
            fprintf(stderr, "error: %s: cannot open: %s\n", path, strerror(errno));
            return 1;
        }
        fclose(probe);
        if (frame >= pose_count) {
            fprintf(stderr, "error: %s/poses.tum holds %lu poses, but %s needs pose %lu\n", dir,
                    (unsigned long)pose_count, path, (unsigned long)frame + 1);
            return 1;
        }
        if (npy_read_cube(path, shape, s->cube, cube_len, err, sizeof err) != 0) {
            fprintf(stderr, "error: frame %lu: %s\n", (unsigned long)frame, err);
            return 1;
        }
        st = semradiff_pipeline_push_frame(s->pipeline, s->cube, cube_len, &s->poses[frame]);
        if (st != SEMRADIFF_OK) {
            fprintf(stderr, "error: frame %lu (%s): ", (unsigned long)frame, path);
            return api_error("semradiff_pipeline_push_frame", st);
        }
        if ((st = semradiff_pipeline_infer(s->pipeline, seed, sampler, &stats)) != SEMRADIFF_OK) {
            fprintf(stderr, "error: frame %lu: ", (unsigned long)frame);
            return api_error("semradiff_pipeline_infer", st);
        }
        if ((st = semradiff_pipeline_points(s->pipeline, &points, &count)) != SEMRADIFF_OK) {
            return api_error("semradiff_pipeline_points", st);
        }
        if (snprintf(path, sizeof path, "%s/%06lu.ply", out_dir, (unsigned long)frame) >= (int)sizeof path ||
            ply_write_points(path, points, count, err, sizeof err) != 0) {
            fprintf(stderr, "error: frame %lu: %s\n", (unsigned long)frame, err);
            return 1;
        }
        printf("frame %lu: M %llu L %llu N %lu, %llu network evaluation(s)\n", (unsigned long)frame,
               (unsigned long long)stats.m, (unsigned long long)stats.l, (unsigned long)count,
               (unsigned long long)stats.evaluations);
    }
    if (frame < pose_count) {
        fprintf(stderr, "warning: %s/poses.tum holds %lu poses for %lu cubes; the rest are unused\n", dir,
                (unsigned long)pose_count, (unsigned long)frame);
    }
    printf("%lu frames, seed %llu, sampler %s; wrote %s/NNNNNN.ply\n", (unsigned long)frame, seed,
           sampler != NULL ? sampler : "(the model's)", out_dir);
    return 0;
}

int main(int argc, char **argv) {
    run_state state = {NULL, NULL, NULL, NULL, NULL};
    unsigned long long seed = 0;
    const char *sampler = argc > 5 ? argv[5] : NULL;
    int status;
    if (argc < 4 || argc > 6) {
        fprintf(stderr, "usage: %s MODEL DIR OUTDIR [SEED] [SAMPLER]\n", argc > 0 ? argv[0] : "run_sequence");
        return 1;
    }
    if (argc > 4 && parse_seed(argv[4], &seed) != 0) {
        fprintf(stderr, "error: SEED %s is not a decimal number below 2^64\n", argv[4]);
        return 1;
    }
    printf("semradiff %s (ABI %u, kernels %s)\n", semradiff_version(), (unsigned)semradiff_abi_version(),
           semradiff_kernels());
    status = run(&state, argv[1], argv[2], argv[3], seed, sampler);
    release(&state);
    return status;
}
