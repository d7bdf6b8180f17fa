/*
 * semradiff.h: the C ABI of semradiff (C99; C++ through extern "C").
 *
 * Radar cubes + poses in, labelled 3D points out. Call sequence, error
 * statuses, threading and no_std notes: targets/capi/README.md and the
 * comments below. Every function returns a semradiff_status (the void ones
 * accept NULL); semradiff_last_error() then says what and where.
 *
 * Threading: calls on different handles may run concurrently; one pipeline
 * handle is used by one thread at a time (lock around it if shared); the
 * error message is per thread (std builds) or one for the program (no_std).
 *
 * Enums: semradiff_status and semradiff_precision are uint32_t in C (the
 * enumerators are their values); semradiff_limits.precision is a uint32_t
 * so that any value a caller writes is checked, never undefined behaviour.
 */

#ifndef SEMRADIFF_H
#define SEMRADIFF_H

/* Generated from targets/capi/src by cbindgen (tests/header.rs); do not edit by hand. */

#include <stddef.h>
#include <stdint.h>

// The ABI version of this header and library: bumped on every change that
// breaks a caller built against an earlier header (a changed signature,
// struct layout or status meaning). Compare it with `semradiff_abi_version()`.
#define SEMRADIFF_ABI_VERSION 1

// Alignment of model storage and of a blob read in place, bytes.
#define SEMRADIFF_STORAGE_ALIGN 64

// Most worker threads a pipeline may ask for (`semradiff_limits.threads`).
#define SEMRADIFF_MAX_THREADS 256

// Size of the message buffer, NUL included.
#define SEMRADIFF_MESSAGE_BYTES 512

// Status of every call: `SEMRADIFF_OK` (0) or why it failed. A failed call
// leaves a message for `semradiff_last_error`.
enum semradiff_status
#if defined(__cplusplus) || __STDC_VERSION__ >= 202311L
  : uint32_t
#endif // defined(__cplusplus) || __STDC_VERSION__ >= 202311L
 {
    // Success.
    SEMRADIFF_OK = 0,
    // A required pointer argument is NULL (the message names it).
    SEMRADIFF_ERR_NULL = 1,
    // Arena or model storage not 64-byte aligned, a blob given to
    // `semradiff_model_init` not 64-byte aligned, or a cube not 4-byte
    // aligned.
    SEMRADIFF_ERR_MISALIGNED = 2,
    // Arena or model storage shorter than needed (the message gives the
    // bytes needed and given).
    SEMRADIFF_ERR_TOO_SMALL = 3,
    // The model bytes were refused: truncated, corrupt, not a model, bad
    // configuration JSON, unknown tensor names, NaN weights, shapes that do
    // not match the configuration.
    SEMRADIFF_ERR_MODEL = 4,
    // `semradiff_limits` invalid: `max_voxels` below the model's M or above
    // its grid's voxel count, `threads` 0 or above 256, `max_edm_steps` 0 or
    // above 1000.
    SEMRADIFF_ERR_LIMITS = 5,
    // Wrong cube length, or a NaN, infinite or negative power (the message
    // gives the flat index).
    SEMRADIFF_ERR_CUBE = 6,
    // Non-finite translation or quaternion, quaternion norm off 1, or a
    // timestamp that is not finite or goes back.
    SEMRADIFF_ERR_POSE = 7,
    // Bad sampler text, `edm:N` above the pipeline's `max_edm_steps`, a
    // precision value outside `semradiff_precision`, a precision the model
    // cannot run in, or a string that is not UTF-8.
    SEMRADIFF_ERR_ARGUMENT = 8,
    // `semradiff_pipeline_infer` before any frame was pushed (or after a
    // reset).
    SEMRADIFF_ERR_NO_FRAMES = 9,
    // A path could not be read, or the system refused a resource (worker
    // threads).
    SEMRADIFF_ERR_IO = 10,
    // Not in this build: without `std`, paths, copied bytes, safetensors,
    // `threads` > 1 and blobs whose header names no runtime preset.
    SEMRADIFF_ERR_UNSUPPORTED = 11,
    // A panic was caught at the boundary (a bug: please report it with the
    // message).
    SEMRADIFF_ERR_INTERNAL = 12,
};
#ifndef __cplusplus
#if __STDC_VERSION__ >= 202311L
typedef enum semradiff_status semradiff_status;
#else
typedef uint32_t semradiff_status;
#endif // __STDC_VERSION__ >= 202311L
#endif // __cplusplus

// Weight precision of both backbones. In `semradiff_limits` the field is a
// `uint32_t` holding one of these values (any other value is refused with
// `SEMRADIFF_ERR_ARGUMENT`, never undefined behaviour).
enum semradiff_precision
#if defined(__cplusplus) || __STDC_VERSION__ >= 202311L
  : uint32_t
#endif // defined(__cplusplus) || __STDC_VERSION__ >= 202311L
 {
    // The model's own: a blob's stored dtype (int8 -> INT8, f16 -> F16,
    // f32 -> F32), an f32 safetensors file -> F32.
    SEMRADIFF_PRECISION_MODEL = 0,
    // Every weight f32 (bit-exact with the repository's goldens).
    SEMRADIFF_PRECISION_F32 = 1,
    // Matrices kept as IEEE halves, computed in f32.
    SEMRADIFF_PRECISION_F16 = 2,
    // Block layers int8 with per-channel scales (stems, heads f32).
    SEMRADIFF_PRECISION_INT8 = 3,
    // INT8 with the attention core in int8 too (opt-in, less accurate).
    SEMRADIFF_PRECISION_INT8_ATTENTION = 4,
};
#ifndef __cplusplus
#if __STDC_VERSION__ >= 202311L
typedef enum semradiff_precision semradiff_precision;
#else
typedef uint32_t semradiff_precision;
#endif // __STDC_VERSION__ >= 202311L
#endif // __cplusplus

// An opened model (opaque in C): configuration, weights and the precision
// they are stored in.
typedef struct semradiff_model semradiff_model;

// A pipeline (opaque in C), placed at the start of its arena.
typedef struct semradiff_pipeline semradiff_pipeline;

// The radar cube a model takes: R range x E elevation x A azimuth bins.
typedef struct semradiff_cube_shape {
    // R: range bins.
    uint32_t range_bins;
    // E: elevation bins.
    uint32_t elevation_bins;
    // A: azimuth bins.
    uint32_t azimuth_bins;
} semradiff_cube_shape;

// What a pipeline's arena is planned for (`semradiff_model_default_limits`
// fills the usual values).
typedef struct semradiff_limits {
    // Stage I voxel cap M (0 = the model's M; never below it). Also the
    // most output points a pipeline holds.
    uint64_t max_voxels;
    // Worker threads, the calling thread included (1 = the calling thread
    // only; 2..=256 needs the std build, which starts a pool of
    // `threads - 1` workers at create). The output does not depend on it.
    uint32_t threads;
    // Longest `edm:N` schedule a later `semradiff_pipeline_infer` may ask
    // for (1..=1000; consistency samplers need 1). Sizes the sampler part
    // of the arena.
    uint32_t max_edm_steps;
    // A `semradiff_precision` value.
    uint32_t precision;
} semradiff_limits;

// The pose of one frame: world_from_radar (maps radar-frame points into
// the world frame) and the time it was taken.
typedef struct semradiff_pose {
    // Seconds; finite and not below the previous push's (equal allowed;
    // `semradiff_pipeline_reset` forgets it).
    double timestamp_s;
    // world_from_radar translation, metres (x, y, z).
    double translation_m[3];
    // world_from_radar rotation as a unit quaternion in TUM order
    // (qx, qy, qz, qw); its norm must be 1 within the runtime's tolerance
    // (1e-3; the runtime normalises it).
    double quaternion_xyzw[4];
} semradiff_pose;

// Counts and wall times of one `semradiff_pipeline_infer`.
typedef struct semradiff_stats {
    // Pre-processing: frames accumulated (<= K).
    uint64_t frames;
    // Pre-processing: filtered points of all accumulated frames.
    uint64_t points_in;
    // Pre-processing: voxels handed to Stage I (= `m`).
    uint64_t voxels;
    // Pre-processing: CFAR detections of all accumulated frames.
    uint64_t detections;
    // Stage I voxels M.
    uint64_t m;
    // Voxels Stage I kept for Stage II, L.
    uint64_t l;
    // Output points N (= the count `semradiff_pipeline_points` gives).
    uint64_t n;
    // Stage II network evaluations.
    uint64_t evaluations;
    // Accumulation wall time, nanoseconds (std: monotonic clock; no_std: 0).
    uint64_t preprocess_ns;
    // Stage I wall time, nanoseconds (no_std: 0).
    uint64_t stage1_ns;
    // Stage II wall time, nanoseconds (no_std: 0).
    uint64_t stage2_ns;
    // Output (labels, voxel centres) wall time, nanoseconds (no_std: 0).
    uint64_t output_ns;
    // Pre-processing: points of the last frame outside the field of view.
    uint64_t dropped_fov;
    // Pre-processing: points inside the field of view but outside the grid.
    uint64_t dropped_grid;
    // Pre-processing: distinct voxels hit before the top-M selection.
    uint64_t nonempty_voxels;
} semradiff_stats;

// One output point: a voxel centre in the current (last pushed) radar
// frame, metres (x forward, y left, z up), and its class label (1 ground,
// 2 tree, 3 pole, 4 wire; 0, free space, is never output). 16 bytes.
typedef struct semradiff_point {
    // Forward, metres.
    float x;
    // Left, metres.
    float y;
    // Up, metres.
    float z;
    // Class label (1..classes-1).
    uint32_t label;
} semradiff_point;



#ifdef __cplusplus
extern "C" {
#endif // __cplusplus

// The library's version, e.g. `"0.1.0"` (a static NUL-terminated string).
const char *semradiff_version(void);

// `SEMRADIFF_ABI_VERSION` of the built library (a caller compiled against
// another header value should refuse to run).
uint32_t semradiff_abi_version(void);

// The kernel set the runtime's table chose for this CPU: `"generic"`,
// `"avx2"`, `"avx512"`, `"avx512-vnni"`, `"amx"`, `"neon"`,
// `"neon-dotprod"` (a static NUL-terminated string).
const char *semradiff_kernels(void);

// The enumerator name of status value `status` (`"SEMRADIFF_ERR_CUBE"`,
// ...); `"unknown"` for a value that is not a `semradiff_status`. A static
// NUL-terminated string.
const char *semradiff_status_name(uint32_t status);

// The message of the calling thread's last failed call, naming the
// function and what was wrong (`""` if no call has failed). Valid until
// this thread's next call into the library. Without std there is one
// message for the whole program (see the crate's threading notes).
const char *semradiff_last_error(void);

// Bytes of storage `semradiff_model_init` needs for a model handle (its
// start 64-byte aligned). Constant for a build of the library.
size_t semradiff_model_storage_bytes(void);

// Opens a model from `len` bytes at `bytes` into caller `storage` (at
// least `semradiff_model_storage_bytes()` bytes, 64-byte aligned) and
// writes the handle (which points into `storage`) to `*out`.
//
// A blob is read in place (zero copy): `bytes` must start 64-byte aligned
// (else `SEMRADIFF_ERR_MISALIGNED`) and stay valid and unchanged until
// `semradiff_model_close`. std: an f32 safetensors file is accepted too
// and copied (bytes need no alignment then). no_std: blobs whose header
// names a runtime preset only (`SEMRADIFF_ERR_UNSUPPORTED` otherwise).
// Errors: NULL, MISALIGNED, TOO_SMALL (storage), MODEL, UNSUPPORTED; on
// any error after the NULL checks `*out` is NULL.
//
// # Safety
// `storage` must be writable for `storage_len` bytes and `bytes` readable
// for `len` bytes, both until `semradiff_model_close`; `out` must be
// writable.
semradiff_status semradiff_model_init(void *storage,
                                      size_t storage_len,
                                      const uint8_t *bytes,
                                      size_t len,
                                      struct semradiff_model **out);

// Opens a model from `len` bytes at `bytes` (a blob or, std, an f32
// safetensors file; any alignment: the bytes are copied, and may be freed
// right after) and writes a library-allocated handle to `*out`.
// no_std: `SEMRADIFF_ERR_UNSUPPORTED` (use `semradiff_model_init`).
// Errors: NULL, MODEL, UNSUPPORTED (`*out` NULL on error).
//
// # Safety
// `bytes` must be readable for `len` bytes during the call; `out` writable.
semradiff_status semradiff_model_open_bytes(const uint8_t *bytes,
                                            size_t len,
                                            struct semradiff_model **out);

// Opens the model file at `path` (NUL-terminated UTF-8; a blob or an f32
// safetensors file, read whole, at most 2 GiB, regular files only) and
// writes a library-allocated handle to `*out`. std only
// (`SEMRADIFF_ERR_UNSUPPORTED` without it). Errors: NULL, ARGUMENT (not
// UTF-8), IO (cannot be read), MODEL, UNSUPPORTED (`*out` NULL on error).
//
// # Safety
// `path` must be a NUL-terminated string; `out` writable.
semradiff_status semradiff_model_open_path(const char *path,
                                           struct semradiff_model **out);

// Closes a model: frees a library-allocated handle, or drops one placed by
// `semradiff_model_init` (the storage and the bytes are the caller's to
// free afterwards). NULL is a no-op. Pipelines created from the model do
// not refer to it (their weights are in their arena).
//
// # Safety
// `model` must be NULL or a handle from `semradiff_model_init` /
// `semradiff_model_open_*` not closed before.
void semradiff_model_close(struct semradiff_model *model);

// Writes the R x E x A shape of the cube `semradiff_pipeline_push_frame`
// takes for `model` to `*out`. Errors: NULL.
//
// # Safety
// `model` must be a live handle or NULL; `out` writable or NULL.
semradiff_status semradiff_model_cube_shape(const struct semradiff_model *model,
                                            struct semradiff_cube_shape *out);

// Writes `model`'s usual limits to `*out`: `max_voxels` = the
// configuration's M, `threads` 1, `max_edm_steps` = what the model's
// default sampler needs (1 for consistency sampling), precision
// `SEMRADIFF_PRECISION_MODEL`. Errors: NULL.
//
// # Safety
// `model` must be a live handle or NULL; `out` writable or NULL.
semradiff_status semradiff_model_default_limits(const struct semradiff_model *model,
                                                struct semradiff_limits *out);

// Writes the precision `SEMRADIFF_PRECISION_MODEL` resolves to for
// `model` (a blob's stored dtype, F32 for safetensors) to `*out`.
// Errors: NULL.
//
// # Safety
// `model` must be a live handle or NULL; `out` writable or NULL.
semradiff_status semradiff_model_precision(const struct semradiff_model *model,
                                           semradiff_precision *out);

// Writes the number of classes S of `model` (free space, label 0,
// included; 5 for the presets) to `*out`. Errors: NULL.
//
// # Safety
// `model` must be a live handle or NULL; `out` writable or NULL.
semradiff_status semradiff_model_classes(const struct semradiff_model *model,
                                         uint32_t *out);

// Writes the exact arena bytes `semradiff_pipeline_create` needs for
// `model` and `*limits` to `*out_bytes`. Errors: NULL, LIMITS, ARGUMENT
// (precision), UNSUPPORTED (threads > 1 without std).
//
// # Safety
// `model` must be a live handle; `limits` readable; `out_bytes` writable
// (each NULL is refused).
semradiff_status semradiff_pipeline_arena_bytes(const struct semradiff_model *model,
                                                const struct semradiff_limits *limits,
                                                size_t *out_bytes);

// Creates a pipeline for `model` and `*limits` in the caller's `arena`
// (64-byte aligned, at least `semradiff_pipeline_arena_bytes` long; the
// handle itself lives at its start) and writes the handle to `*out`. The
// weights are copied into the arena in the limits' precision, so `model`
// may be closed right after. std with `threads > 1`: starts the worker
// pool (`threads - 1` threads). Errors: NULL, MISALIGNED, TOO_SMALL,
// LIMITS, ARGUMENT, MODEL (weights vs configuration), IO (threads),
// UNSUPPORTED; on any error after the NULL checks `*out` is NULL.
//
// # Safety
// `model` must be a live handle; `limits` readable; `arena` writable for
// `arena_len` bytes and given to the pipeline until
// `semradiff_pipeline_destroy`; `out` writable.
semradiff_status semradiff_pipeline_create(const struct semradiff_model *model,
                                           const struct semradiff_limits *limits,
                                           void *arena,
                                           size_t arena_len,
                                           struct semradiff_pipeline **out);

// Pushes one frame: `cube_len` = R x E x A float32 linear powers (finite
// and not negative) at `cube` (4-byte aligned), index `(r * E + e) * A + a`
// (docs/preprocessing.md; `semradiff_model_cube_shape` gives R, E, A), and
// its `*pose`. The cube is only read during the call. On error the ring is
// unchanged. Any push invalidates the points of the last infer (count 0).
// Errors: NULL, MISALIGNED, CUBE (length, NaN / infinite / negative power:
// the message gives the flat index), POSE.
//
// # Safety
// `pipeline` must be a live handle not used by another thread meanwhile;
// `cube` readable for `cube_len` floats; `pose` readable.
semradiff_status semradiff_pipeline_push_frame(struct semradiff_pipeline *pipeline,
                                               const float *cube,
                                               size_t cube_len,
                                               const struct semradiff_pose *pose);

// Accumulates the ring and runs both stages with noise `seed` and
// `sampler` (NUL-terminated: `"cd"`, `"cd:N"` (N <= 8), `"cd:S1,S2,..."`,
// `"edm:N"` (N <= the limits' `max_edm_steps`; runs the model's EDM
// teacher, ARGUMENT for a model without one); NULL = the model's
// default). The points are then `semradiff_pipeline_points`; `*stats`
// (may be NULL) gets the counts and times. Allocates nothing. Errors:
// NULL, ARGUMENT (sampler), NO_FRAMES.
//
// # Safety
// `pipeline` must be a live handle not used by another thread meanwhile;
// `sampler` NULL or NUL-terminated; `stats` NULL or writable.
semradiff_status semradiff_pipeline_infer(struct semradiff_pipeline *pipeline,
                                          uint64_t seed,
                                          const char *sampler,
                                          struct semradiff_stats *stats);

// Writes the last infer's points (`*count` = N of them, 16 bytes each, in
// the arena) to `*points` / `*count`; they stay valid until the next push,
// infer, reset or destroy. Count 0 before any infer and after a push.
// Errors: NULL.
//
// # Safety
// `pipeline` must be a live handle; `points` and `count` writable.
semradiff_status semradiff_pipeline_points(const struct semradiff_pipeline *pipeline,
                                           const struct semradiff_point **points,
                                           size_t *count);

// Forgets every frame and the last timestamp (e.g. after a gap in the
// stream); the points become invalid. Errors: NULL.
//
// # Safety
// `pipeline` must be a live handle not used by another thread meanwhile.
semradiff_status semradiff_pipeline_reset(struct semradiff_pipeline *pipeline);

// Writes the number of frames in the ring (at most K, the model's
// `frames`) to `*out`. Errors: NULL.
//
// # Safety
// `pipeline` must be a live handle; `out` writable.
semradiff_status semradiff_pipeline_frames(const struct semradiff_pipeline *pipeline,
                                           size_t *out);

// Writes the arena bytes the pipeline used (handle, points and the
// runtime's high-water mark) to `*out`; equals
// `semradiff_pipeline_arena_bytes` for its model and limits. Errors: NULL.
//
// # Safety
// `pipeline` must be a live handle; `out` writable.
semradiff_status semradiff_pipeline_arena_used(const struct semradiff_pipeline *pipeline,
                                               size_t *out);

// Destroys a pipeline: joins its worker pool (std) and drops the handle.
// The arena is the caller's to free or reuse afterwards. NULL is a no-op.
//
// # Safety
// `pipeline` must be NULL or a live handle, destroyed once, not in use by
// another thread.
void semradiff_pipeline_destroy(struct semradiff_pipeline *pipeline);

#ifdef __cplusplus
}  // extern "C"
#endif  // __cplusplus

#endif  /* SEMRADIFF_H */
