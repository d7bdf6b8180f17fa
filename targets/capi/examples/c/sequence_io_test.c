/*
 * sequence_io_test.c: the example's file readers refuse malformed files
 * with a message naming them, and never read out of bounds (ci.sh runs it
 * under ASan + UBSan). Needs only the types of semradiff.h.
 *
 *   sequence_io_test SCRATCH_DIR
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "sequence_io.h"

static int failures = 0;
static char scratch[1024];

#define CHECK(cond, ...)                                                                                               \
    do {                                                                                                               \
        if (!(cond)) {                                                                                                 \
            fprintf(stderr, "FAIL %s:%d: ", __FILE__, __LINE__);                                                       \
            fprintf(stderr, __VA_ARGS__);                                                                              \
            fprintf(stderr, "\n");                                                                                     \
            failures++;                                                                                                \
        }                                                                                                              \
    } while (0)

static const char *path_of(const char *name) {
    static char path[2048];
    snprintf(path, sizeof path, "%s/%s", scratch, name);
    return path;
}

static void write_file(const char *path, const void *bytes, size_t len) {
    FILE *f = fopen(path, "wb");
    if (f == NULL || fwrite(bytes, 1, len, f) != len || fclose(f) != 0) {
        fprintf(stderr, "cannot write %s\n", path);
        exit(2);
    }
}

/* An .npy v1.0 image of `header` (padded to 64 bytes) and `data_len` bytes of `data`. */
static size_t npy_image(unsigned char *out, const char *header, const void *data, size_t data_len) {
    size_t len = strlen(header), total = 10 + len + 1, padded = (total + 63) / 64 * 64, i;
    memcpy(out, "\x93NUMPY\x01\x00", 8);
    out[8] = (unsigned char)((padded - 10) & 0xff);
    out[9] = (unsigned char)((padded - 10) >> 8);
    memcpy(out + 10, header, len);
    for (i = 10 + len; i < padded - 1; i++) {
        out[i] = ' ';
    }
    out[padded - 1] = '\n';
    memcpy(out + padded, data, data_len);
    return padded + data_len;
}

static const semradiff_cube_shape shape = {2, 3, 4};
#define CUBE_LEN 24

/* Reads `image` as a cube; returns the error text ("" on success). */
static const char *read_image(const unsigned char *image, size_t len, float *cube) {
    static char err[SEQUENCE_IO_ERROR_BYTES];
    const char *path = path_of("cube.npy");
    write_file(path, image, len);
    err[0] = '\0';
    if (npy_read_cube(path, shape, cube, CUBE_LEN, err, sizeof err) == 0) {
        return "";
    }
    CHECK(strstr(err, "cube.npy") != NULL, "error does not name the file: %s", err);
    return err;
}

static void test_npy(void) {
    static const char *good = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4), }";
    unsigned char image[4096];
    float values[CUBE_LEN], cube[CUBE_LEN];
    size_t len, cut, i;
    const char *e;
    memset(image, 0, sizeof image);
    for (i = 0; i < CUBE_LEN; i++) {
        values[i] = (float)i * 0.25f - 1.0f;
    }
    /* A valid cube (this test runs on little-endian hosts). */
    len = npy_image(image, good, values, sizeof values);
    e = read_image(image, len, cube);
    CHECK(*e == '\0', "valid cube refused: %s", e);
    CHECK(memcmp(cube, values, sizeof values) == 0, "values differ");
    /* Keys in another order, double quotes, no trailing comma. */
    len = npy_image(image, "{\"shape\": (2,3,4), \"fortran_order\": False, \"descr\": \"<f4\"}", values, sizeof values);
    CHECK(*read_image(image, len, cube) == '\0', "equivalent header refused");

    /* Every truncation of a valid file is an error, never a crash. */
    len = npy_image(image, good, values, sizeof values);
    for (cut = 0; cut < len; cut++) {
        CHECK(*read_image(image, cut, cube) != '\0', "a file cut at %lu bytes was accepted", (unsigned long)cut);
    }
    /* One byte too many. */
    CHECK(strstr(read_image(image, len + 1, cube), "holds more") != NULL, "trailing byte accepted");

    {
        static const struct {
            const char *header, *expect;
        } cases[] = {
            {"{'descr': '>f4', 'fortran_order': False, 'shape': (2, 3, 4), }", "dtype is '>f4'"},
            {"{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3, 4), }", "dtype is '<f8'"},
            {"{'descr': '<f4', 'fortran_order': True, 'shape': (2, 3, 4), }", "Fortran"},
            {"{'descr': '<f4', 'fortran_order': False, 'shape': (2, 4, 3), }", "not the model's"},
            {"{'descr': '<f4', 'fortran_order': False, 'shape': (24,), }", "not the model's"},
            {"{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4, 1), }", "not the model's"},
            {"{'descr': '<f4', 'fortran_order': False, 'shape': (99999999999999999999, 3, 4), }", "tuple"},
            {"{'descr': '<f4', 'fortran_order': False, 'shape': (-2, 3, 4), }", "tuple"},
            {"{'descr': '<f4', 'fortran_order': False, }", "lacks 'shape'"},
            {"{'descr': '<f4', 'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4), }", "repeated"},
            {"{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4), 'x': 1}", "unknown"},
            {"{'descr': '<f4' 'fortran_order': False, 'shape': (2, 3, 4)}", "expected ','"},
            {"{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4)} x", "text after"},
            {"{'descr': '<f4', 'fortran_order': 0, 'shape': (2, 3, 4)}", "True or False"},
            {"{'descr': '<f4', 'fortran_order': False, 'shape': [2, 3, 4]}", "tuple"},
            {"{'descr: '<f4', 'fortran_order': False, 'shape': (2, 3, 4)}", "malformed"},
            {"[]", "dict"},
            {"", "dict"},
        };
        for (i = 0; i < sizeof cases / sizeof cases[0]; i++) {
            len = npy_image(image, cases[i].header, values, sizeof values);
            e = read_image(image, len, cube);
            CHECK(strstr(e, cases[i].expect) != NULL, "header %s: error '%s' lacks '%s'", cases[i].header, e,
                  cases[i].expect);
        }
    }
    /* Magic, version, a non-ASCII header, a header length past the file. */
    len = npy_image(image, good, values, sizeof values);
    image[1] = 'X';
    CHECK(strstr(read_image(image, len, cube), "magic") != NULL, "bad magic accepted");
    image[1] = 'N';
    image[6] = 3;
    CHECK(strstr(read_image(image, len, cube), "version 3.0") != NULL, "version 3.0 accepted");
    image[6] = 1;
    image[20] = (unsigned char)0xe9;
    CHECK(strstr(read_image(image, len, cube), "ASCII") != NULL, "non-ASCII header accepted");
    image[20] = ' ';
    image[8] = 0xff;
    image[9] = 0xff;
    CHECK(*read_image(image, len, cube) != '\0', "header length past the end accepted");
    /* Version 2.0: a 4-byte header length. */
    {
        unsigned char v2[4096];
        size_t hlen = strlen(good), total = 12 + hlen + 1, padded = (total + 63) / 64 * 64;
        memcpy(v2, "\x93NUMPY\x02\x00", 8);
        v2[8] = (unsigned char)(padded - 12);
        v2[9] = v2[10] = v2[11] = 0;
        memcpy(v2 + 12, good, hlen);
        memset(v2 + 12 + hlen, ' ', padded - 13 - hlen);
        v2[padded - 1] = '\n';
        memcpy(v2 + padded, values, sizeof values);
        CHECK(*read_image(v2, padded + sizeof values, cube) == '\0', "version 2.0 refused");
        v2[11] = 0x7f; /* a 2 GiB header */
        CHECK(strstr(read_image(v2, padded + sizeof values, cube), "exceeds") != NULL, "huge header accepted");
    }
    /* A missing file. */
    {
        char err[SEQUENCE_IO_ERROR_BYTES];
        CHECK(npy_read_cube(path_of("missing.npy"), shape, cube, CUBE_LEN, err, sizeof err) != 0 &&
                  strstr(err, "missing.npy") != NULL,
              "missing file: '%s'", err);
    }
}

/* Reads `text` as a TUM file; returns the error text ("" on success). */
static const char *read_tum(const char *text, size_t len, semradiff_pose **poses, size_t *count) {
    static char err[SEQUENCE_IO_ERROR_BYTES];
    const char *path = path_of("poses.tum");
    write_file(path, text, len);
    err[0] = '\0';
    if (tum_read(path, poses, count, err, sizeof err) == 0) {
        return "";
    }
    CHECK(strstr(err, "poses.tum") != NULL, "error does not name the file: %s", err);
    CHECK(*poses == NULL && *count == 0, "an error left poses behind");
    return err;
}

static void test_tum(void) {
    static const char good[] = "\xef\xbb\xbf# t tx ty tz qx qy qz qw\n"
                               "\n"
                               "0.2 1 -2.5 3e-3 0 0 0.7071067811865476 0.7071067811865476 # yaw 90\r\n"
                               "  0.4\t4 5 6 0 0 0 1\n"
                               "0.6 7 8 9 0 0 0 1";
    semradiff_pose *poses = NULL;
    size_t count = 0, i;
    const char *e = read_tum(good, sizeof good - 1, &poses, &count);
    CHECK(*e == '\0' && count == 3, "valid trajectory: '%s', %lu poses", e, (unsigned long)count);
    if (count == 3) {
        CHECK(poses[0].timestamp_s == 0.2 && poses[0].translation_m[1] == -2.5 && poses[0].translation_m[2] == 3e-3,
              "pose 0 numbers");
        CHECK(poses[0].quaternion_xyzw[3] == 0.7071067811865476, "pose 0 quaternion");
        CHECK(poses[2].translation_m[0] == 7.0 && poses[2].quaternion_xyzw[3] == 1.0, "pose 2 (no final newline)");
    }
    free(poses);
    {
        static const struct {
            const char *text, *expect;
        } cases[] = {
            {"0 0 0 0 0 0 0\n", "poses.tum:1: expected 8 fields"},
            {"# c\n0 0 0 0 0 0 0 1 9\n", "poses.tum:2: expected 8 fields"},
            {"0 0 x 0 0 0 0 1\n", "field `ty` is not a number"},
            {"0 0 1.5.2 0 0 0 0 1\n", "field `ty` is not a number"},
            {"nan 0 0 0 0 0 0 1\n", "field `timestamp` is not finite"},
            {"0 inf 0 0 0 0 0 1\n", "field `tx` is not finite"},
            {"0 1e999 0 0 0 0 0 1\n", "field `tx` is not finite"},
        };
        for (i = 0; i < sizeof cases / sizeof cases[0]; i++) {
            e = read_tum(cases[i].text, strlen(cases[i].text), &poses, &count);
            CHECK(strstr(e, cases[i].expect) != NULL, "%s: error '%s' lacks '%s'", cases[i].text, e, cases[i].expect);
        }
    }
    e = read_tum("0 0 0 0 0 0 0 1\n0 0\0 0 0 0 0 0 1\n", 33, &poses, &count);
    CHECK(strstr(e, "poses.tum:2: not text") != NULL, "NUL byte: '%s'", e);
    {
        static char text[3000];
        memset(text, ' ', sizeof text);
        memcpy(text, "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1", 31);
        e = read_tum(text, sizeof text, &poses, &count);
        CHECK(strstr(e, "poses.tum:2: longer than 1024 bytes") != NULL, "long line: '%s'", e);
    }
    e = read_tum("", 0, &poses, &count);
    CHECK(*e == '\0' && count == 0 && poses == NULL, "empty file: '%s'", e);
    {
        char err[SEQUENCE_IO_ERROR_BYTES];
        CHECK(tum_read(path_of("missing.tum"), &poses, &count, err, sizeof err) != 0 &&
                  strstr(err, "missing.tum") != NULL,
              "missing file: '%s'", err);
    }
}

static void test_ply(void) {
    static const char header[] =
        "ply\nformat binary_little_endian 1.0\n"
        "comment semradiff run: semantic voxel centres, radar frame (x forward, y left, z up), metres\n"
        "comment labels: 1 ground, 2 tree, 3 pole, 4 wire\nelement vertex 2\n"
        "property float x\nproperty float y\nproperty float z\nproperty uchar label\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";
    static const unsigned char records[32] = {
        0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0xc0, 0x00, 0x00, 0x40, 0x40, 3,   255, 192, 203, /* 1, -2, 3, pole */
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 7,   128, 128, 128, /* label 7: grey */
    };
    const semradiff_point points[2] = {{1.0f, -2.0f, 3.0f, 3}, {0.0f, 0.0f, 0.0f, 7}};
    char err[SEQUENCE_IO_ERROR_BYTES];
    unsigned char got[1024];
    size_t n;
    FILE *f;
    CHECK(ply_write_points(path_of("p.ply"), points, 2, err, sizeof err) == 0, "%s", err);
    f = fopen(path_of("p.ply"), "rb");
    n = f != NULL ? fread(got, 1, sizeof got, f) : 0;
    if (f != NULL) {
        fclose(f);
    }
    CHECK(n == sizeof header - 1 + sizeof records, "PLY of %lu bytes", (unsigned long)n);
    CHECK(memcmp(got, header, sizeof header - 1) == 0, "PLY header differs");
    CHECK(memcmp(got + sizeof header - 1, records, sizeof records) == 0, "PLY records differ");
    CHECK(ply_write_points(path_of("no/such/dir.ply"), points, 2, err, sizeof err) != 0 && strstr(err, "dir.ply"),
          "unwritable path: '%s'", err);
}

int main(int argc, char **argv) {
    if (argc != 2 || strlen(argv[1]) >= sizeof scratch - 64) {
        fprintf(stderr, "usage: sequence_io_test SCRATCH_DIR\n");
        return 2;
    }
    strcpy(scratch, argv[1]);
    test_npy();
    test_tum();
    test_ply();
    if (failures > 0) {
        fprintf(stderr, "sequence_io_test: %d check(s) failed\n", failures);
        return 1;
    }
    printf("sequence_io_test: all checks passed\n");
    return 0;
}
