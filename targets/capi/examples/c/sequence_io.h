/*
 * sequence_io.h: the files of the examples, in plain C99.
 *
 *   DIR/NNNNNN.npy   one radar cube per frame: NumPy .npy v1.0 or v2.0,
 *                    '<f4' (float32 little endian), C order, shape
 *                    (R, E, A) = range x elevation x azimuth bins
 *   DIR/poses.tum    one pose per frame: `t tx ty tz qx qy qz qw`
 *                    (seconds, metres, unit quaternion scalar last,
 *                    world_from_radar)
 *   OUT/NNNNNN.ply   the labelled points of a frame, byte for byte what
 *                    `semradiff run` writes
 *
 * (`semradiff dataset export --data SEQDIR --out DIR` writes DIR from a
 * simulated sequence.) Every function returns 0 on success, or -1 with a
 * message naming the file (and line) in `err` (always NUL-terminated).
 * Malformed input is an error, never undefined behaviour.
 */
#ifndef SEQUENCE_IO_H
#define SEQUENCE_IO_H

#include <stddef.h>
#include <stdint.h>

#include <semradiff.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Room for an error message, bytes (NUL included). */
#define SEQUENCE_IO_ERROR_BYTES 512

/*
 * Reads the cube at `path` into `values` (`count` floats, count = R * E *
 * A). The header must say '<f4', fortran_order False and shape exactly
 * (shape.range_bins, shape.elevation_bins, shape.azimuth_bins); the file
 * must hold exactly the data bytes the shape needs.
 */
int npy_read_cube(const char *path, semradiff_cube_shape shape, float *values, size_t count, char *err,
                  size_t err_len);

/*
 * Reads the TUM trajectory at `path`: `*poses` becomes a malloc'ed array of
 * `*count` poses (free() it; NULL when the file holds none or on error). Blank lines
 * and `#` comments are skipped; every number must be finite. The poses'
 * quaternions are checked by the library when a frame is pushed.
 */
int tum_read(const char *path, semradiff_pose **poses, size_t *count, char *err, size_t err_len);

/*
 * Writes `count` points to `path` as `semradiff run` does: binary little
 * endian PLY, columns x y z (float, metres, radar frame) label red green
 * blue (uchar), the class colours of `semradiff run`.
 */
int ply_write_points(const char *path, const semradiff_point *points, size_t count, char *err, size_t err_len);

#ifdef __cplusplus
}
#endif

#endif /* SEQUENCE_IO_H */
