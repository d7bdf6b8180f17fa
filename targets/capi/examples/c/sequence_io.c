/*
 * sequence_io.c: .npy cubes, TUM poses and PLY points (see sequence_io.h).
 */
#include "sequence_io.h"

#include <ctype.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* Largest .npy header accepted, bytes (numpy writes well under 1 KiB). */
#define NPY_MAX_HEADER_BYTES (1u << 20)
/* Longest TUM line accepted, bytes (the tools' limit). */
#define TUM_MAX_LINE_BYTES 1024

static int fail(char *err, size_t err_len, const char *fmt, ...) {
    va_list args;
    if (err_len > 0) {
        va_start(args, fmt);
        vsnprintf(err, err_len, fmt, args);
        va_end(args);
    }
    return -1;
}

static int host_is_little_endian(void) {
    const uint32_t one = 1;
    unsigned char first;
    memcpy(&first, &one, 1);
    return first == 1;
}

/* ------------------------------------------------------------------ .npy */

/* A cursor over the header's dict literal. */
typedef struct npy_text {
    const char *at;
    const char *end;
} npy_text;

static void npy_skip_space(npy_text *t) {
    while (t->at < t->end && (*t->at == ' ' || *t->at == '\t' || *t->at == '\n' || *t->at == '\r')) {
        t->at++;
    }
}

static int npy_eat(npy_text *t, char c) {
    npy_skip_space(t);
    if (t->at < t->end && *t->at == c) {
        t->at++;
        return 1;
    }
    return 0;
}

/* A quoted string ('...' or "...") of at most `len - 1` bytes into `out`. */
static int npy_string(npy_text *t, char *out, size_t len) {
    char quote;
    size_t n = 0;
    npy_skip_space(t);
    if (t->at >= t->end || (*t->at != '\'' && *t->at != '"')) {
        return 0;
    }
    quote = *t->at++;
    while (t->at < t->end && *t->at != quote) {
        if (n + 1 >= len) {
            return 0;
        }
        out[n++] = *t->at++;
    }
    if (t->at >= t->end) {
        return 0;
    }
    t->at++;
    out[n] = '\0';
    return 1;
}

/* True or False. */
static int npy_bool(npy_text *t, int *out) {
    npy_skip_space(t);
    if (t->end - t->at >= 4 && memcmp(t->at, "True", 4) == 0) {
        t->at += 4;
        *out = 1;
        return 1;
    }
    if (t->end - t->at >= 5 && memcmp(t->at, "False", 5) == 0) {
        t->at += 5;
        *out = 0;
        return 1;
    }
    return 0;
}

/* A tuple of up to `max` non-negative integers below 2^40: `()`, `(5,)`, `(2, 3)`. */
static int npy_tuple(npy_text *t, uint64_t *dims, size_t max, size_t *count) {
    *count = 0;
    if (!npy_eat(t, '(')) {
        return 0;
    }
    for (;;) {
        uint64_t v = 0;
        int digits = 0;
        if (npy_eat(t, ')')) {
            return 1;
        }
        npy_skip_space(t);
        while (t->at < t->end && isdigit((unsigned char)*t->at)) {
            v = v * 10 + (uint64_t)(*t->at++ - '0');
            if (v >= ((uint64_t)1 << 40)) {
                return 0;
            }
            digits++;
        }
        if (digits == 0 || *count == max) {
            return 0;
        }
        dims[(*count)++] = v;
        if (!npy_eat(t, ',')) {
            return npy_eat(t, ')');
        }
    }
}

/* Checks the header text against what a cube of `shape` needs. */
static int npy_check_header(const char *path, const char *text, size_t len, semradiff_cube_shape shape, char *err,
                            size_t err_len) {
    npy_text t;
    int have_descr = 0, have_order = 0, have_shape = 0, fortran = 0;
    char descr[16];
    uint64_t dims[8];
    size_t ndims = 0;
    t.at = text;
    t.end = text + len;
    if (!npy_eat(&t, '{')) {
        return fail(err, err_len, "%s: malformed .npy header: expected a dict literal", path);
    }
    while (!npy_eat(&t, '}')) {
        char key[32];
        if (!npy_string(&t, key, sizeof key) || !npy_eat(&t, ':')) {
            return fail(err, err_len, "%s: malformed .npy header: expected 'key': value", path);
        }
        if (strcmp(key, "descr") == 0 && !have_descr) {
            if (!npy_string(&t, descr, sizeof descr)) {
                return fail(err, err_len, "%s: malformed .npy header: 'descr' is not a short string", path);
            }
            have_descr = 1;
        } else if (strcmp(key, "fortran_order") == 0 && !have_order) {
            if (!npy_bool(&t, &fortran)) {
                return fail(err, err_len, "%s: malformed .npy header: 'fortran_order' must be True or False", path);
            }
            have_order = 1;
        } else if (strcmp(key, "shape") == 0 && !have_shape) {
            if (!npy_tuple(&t, dims, sizeof dims / sizeof dims[0], &ndims)) {
                return fail(err, err_len, "%s: malformed .npy header: 'shape' must be a tuple of integers", path);
            }
            have_shape = 1;
        } else {
            return fail(err, err_len, "%s: .npy header has an unknown or repeated key '%s'", path, key);
        }
        if (!npy_eat(&t, ',')) {
            if (!npy_eat(&t, '}')) {
                return fail(err, err_len, "%s: malformed .npy header: expected ',' or '}'", path);
            }
            break;
        }
    }
    npy_skip_space(&t);
    if (t.at != t.end) {
        return fail(err, err_len, "%s: malformed .npy header: text after the dict", path);
    }
    if (!have_descr || !have_order || !have_shape) {
        return fail(err, err_len, "%s: .npy header lacks '%s'", path,
                    !have_descr ? "descr" : !have_order ? "fortran_order" : "shape");
    }
    if (strcmp(descr, "<f4") != 0) {
        return fail(err, err_len, "%s: dtype is '%s', expected '<f4' (float32 little endian)", path, descr);
    }
    if (fortran) {
        return fail(err, err_len, "%s: Fortran (column-major) order is not supported; save the cube in C order", path);
    }
    if (ndims != 3 || dims[0] != shape.range_bins || dims[1] != shape.elevation_bins ||
        dims[2] != shape.azimuth_bins) {
        return fail(err, err_len, "%s: cube shape is not the model's (R, E, A) = (%u, %u, %u)", path,
                    (unsigned)shape.range_bins, (unsigned)shape.elevation_bins, (unsigned)shape.azimuth_bins);
    }
    return 0;
}

/* Reads the preamble and header of `f`; leaves it at the first data byte. */
static int npy_read_header(FILE *f, const char *path, semradiff_cube_shape shape, char *err, size_t err_len) {
    unsigned char pre[12];
    size_t header_len;
    char *text;
    int rc;
    size_t i;
    if (fread(pre, 1, 10, f) != 10) {
        return fail(err, err_len, "%s: not an .npy file (shorter than its preamble)", path);
    }
    if (memcmp(pre, "\x93NUMPY", 6) != 0) {
        return fail(err, err_len, "%s: bad magic: not an .npy file", path);
    }
    if (pre[6] == 1 && pre[7] == 0) {
        header_len = (size_t)pre[8] | (size_t)pre[9] << 8;
    } else if (pre[6] == 2 && pre[7] == 0) {
        if (fread(pre + 10, 1, 2, f) != 2) {
            return fail(err, err_len, "%s: truncated: the file ends inside its preamble", path);
        }
        header_len = (size_t)pre[8] | (size_t)pre[9] << 8 | (size_t)pre[10] << 16 | (size_t)pre[11] << 24;
    } else {
        return fail(err, err_len, "%s: unsupported .npy format version %u.%u (supported: 1.0, 2.0)", path,
                    (unsigned)pre[6], (unsigned)pre[7]);
    }
    if (header_len > NPY_MAX_HEADER_BYTES) {
        return fail(err, err_len, "%s: .npy header of %lu bytes exceeds the limit of %u", path,
                    (unsigned long)header_len, NPY_MAX_HEADER_BYTES);
    }
    text = (char *)malloc(header_len + 1);
    if (text == NULL) {
        return fail(err, err_len, "%s: out of memory reading the .npy header", path);
    }
    if (fread(text, 1, header_len, f) != header_len) {
        free(text);
        return fail(err, err_len, "%s: truncated: the file ends inside its header", path);
    }
    for (i = 0; i < header_len; i++) {
        if ((unsigned char)text[i] >= 0x80 || text[i] == '\0') {
            free(text);
            return fail(err, err_len, "%s: .npy header is not ASCII text", path);
        }
    }
    text[header_len] = '\0';
    rc = npy_check_header(path, text, header_len, shape, err, err_len);
    free(text);
    return rc;
}

int npy_read_cube(const char *path, semradiff_cube_shape shape, float *values, size_t count, char *err,
                  size_t err_len) {
    FILE *f;
    size_t got;
    int extra;
    if ((uint64_t)shape.range_bins * shape.elevation_bins * shape.azimuth_bins != (uint64_t)count) {
        return fail(err, err_len, "%s: the buffer holds %lu values, the shape needs R * E * A", path,
                    (unsigned long)count);
    }
    f = fopen(path, "rb");
    if (f == NULL) {
        return fail(err, err_len, "%s: cannot open", path);
    }
    if (npy_read_header(f, path, shape, err, err_len) != 0) {
        fclose(f);
        return -1;
    }
    got = fread(values, sizeof(float), count, f);
    extra = fgetc(f);
    if (ferror(f)) {
        fclose(f);
        return fail(err, err_len, "%s: read error", path);
    }
    fclose(f);
    if (got != count || extra != EOF) {
        return fail(err, err_len, "%s: the shape (%u, %u, %u) needs %lu data bytes, the file holds %s", path,
                    (unsigned)shape.range_bins, (unsigned)shape.elevation_bins, (unsigned)shape.azimuth_bins,
                    (unsigned long)(count * sizeof(float)), got != count ? "fewer" : "more");
    }
    if (!host_is_little_endian()) {
        size_t i;
        for (i = 0; i < count; i++) {
            unsigned char b[4], r[4];
            memcpy(b, &values[i], 4);
            r[0] = b[3];
            r[1] = b[2];
            r[2] = b[1];
            r[3] = b[0];
            memcpy(&values[i], r, 4);
        }
    }
    return 0;
}

/* ------------------------------------------------------------------ TUM */

/* Parses the 8 numbers of a data line (comment removed) into `pose`; 0, or
 * -1 with the problem in `problem`. */
static int tum_parse_line(char *text, semradiff_pose *pose, char *problem, size_t problem_len) {
    static const char *const names[8] = {"timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"};
    double v[8];
    char *at = text;
    int i;
    for (i = 0; i < 8; i++) {
        char *end;
        while (*at == ' ' || *at == '\t') {
            at++;
        }
        if (*at == '\0') {
            return fail(problem, problem_len, "expected 8 fields `timestamp tx ty tz qx qy qz qw`, found %d", i);
        }
        v[i] = strtod(at, &end);
        if (end == at || (*end != '\0' && *end != ' ' && *end != '\t')) {
            return fail(problem, problem_len, "field `%s` is not a number", names[i]);
        }
        if (!isfinite(v[i])) {
            return fail(problem, problem_len, "field `%s` is not finite", names[i]);
        }
        at = end;
    }
    while (*at == ' ' || *at == '\t') {
        at++;
    }
    if (*at != '\0') {
        return fail(problem, problem_len, "expected 8 fields `timestamp tx ty tz qx qy qz qw`, found more");
    }
    pose->timestamp_s = v[0];
    for (i = 0; i < 3; i++) {
        pose->translation_m[i] = v[1 + i];
    }
    for (i = 0; i < 4; i++) {
        pose->quaternion_xyzw[i] = v[4 + i];
    }
    return 0;
}

/* Strips a `#` comment, a CR and surrounding blanks in place; returns the start. */
static char *tum_trim(char *line) {
    char *hash = strchr(line, '#');
    size_t n;
    if (hash != NULL) {
        *hash = '\0';
    }
    while (*line == ' ' || *line == '\t') {
        line++;
    }
    n = strlen(line);
    while (n > 0 && (line[n - 1] == ' ' || line[n - 1] == '\t' || line[n - 1] == '\r')) {
        line[--n] = '\0';
    }
    return line;
}

/* Reads one line of at most TUM_MAX_LINE_BYTES bytes (without its '\n')
 * into `line`: 1 read, 0 end of file, -1 a NUL byte, -2 too long. */
static int tum_next_line(FILE *f, char *line) {
    size_t n = 0;
    int c = getc(f);
    if (c == EOF) {
        return 0;
    }
    while (c != EOF && c != '\n') {
        if (c == '\0') {
            return -1;
        }
        if (n == TUM_MAX_LINE_BYTES) {
            return -2;
        }
        line[n++] = (char)c;
        c = getc(f);
    }
    line[n] = '\0';
    return 1;
}

/* tum_read on an open file; on error `*poses` may hold a partial array. */
static int tum_read_file(FILE *f, const char *path, semradiff_pose **poses, size_t *count, char *err,
                         size_t err_len) {
    char line[TUM_MAX_LINE_BYTES + 1];
    size_t capacity = 0;
    unsigned long lineno = 0;
    int got;
    while ((got = tum_next_line(f, line)) != 0) {
        char problem[128];
        char *text = line;
        lineno++;
        if (got < 0) {
            return fail(err, err_len, got == -1 ? "%s:%lu: not text (a NUL byte)" : "%s:%lu: longer than 1024 bytes",
                        path, lineno);
        }
        if (lineno == 1 && strncmp(line, "\xef\xbb\xbf", 3) == 0) {
            text += 3; /* a UTF-8 byte order mark */
        }
        text = tum_trim(text);
        if (*text == '\0') {
            continue;
        }
        if (*count == capacity) {
            size_t grown = capacity == 0 ? 64 : capacity * 2;
            semradiff_pose *bigger = (semradiff_pose *)realloc(*poses, grown * sizeof **poses);
            if (bigger == NULL) {
                return fail(err, err_len, "%s: out of memory", path);
            }
            *poses = bigger;
            capacity = grown;
        }
        if (tum_parse_line(text, &(*poses)[*count], problem, sizeof problem) != 0) {
            return fail(err, err_len, "%s:%lu: %s", path, lineno, problem);
        }
        (*count)++;
    }
    if (ferror(f)) {
        return fail(err, err_len, "%s: read error", path);
    }
    return 0;
}

int tum_read(const char *path, semradiff_pose **poses, size_t *count, char *err, size_t err_len) {
    int rc;
    FILE *f = fopen(path, "rb");
    *poses = NULL;
    *count = 0;
    if (f == NULL) {
        return fail(err, err_len, "%s: cannot open", path);
    }
    rc = tum_read_file(f, path, poses, count, err, err_len);
    fclose(f);
    if (rc != 0) {
        free(*poses);
        *poses = NULL;
        *count = 0;
    }
    return rc;
}

/* ------------------------------------------------------------------ PLY */

/* `semradiff run`'s class colours (tools/src/dataset CLASS_COLOURS), grey past them. */
static void class_colour(uint32_t label, unsigned char rgb[3]) {
    static const unsigned char colours[5][3] = {
        {128, 128, 128}, /* 0 free */
        {0, 0, 255},     /* 1 ground */
        {0, 255, 0},     /* 2 tree */
        {255, 192, 203}, /* 3 pole */
        {255, 0, 0},     /* 4 wire */
    };
    static const unsigned char grey[3] = {128, 128, 128};
    memcpy(rgb, label < 5 ? colours[label] : grey, 3);
}

static void put_f32_le(unsigned char *out, float v) {
    uint32_t bits;
    memcpy(&bits, &v, 4);
    out[0] = (unsigned char)(bits & 0xff);
    out[1] = (unsigned char)(bits >> 8 & 0xff);
    out[2] = (unsigned char)(bits >> 16 & 0xff);
    out[3] = (unsigned char)(bits >> 24 & 0xff);
}

int ply_write_points(const char *path, const semradiff_point *points, size_t count, char *err, size_t err_len) {
    size_t i;
    int ok;
    FILE *f = fopen(path, "wb");
    if (f == NULL) {
        return fail(err, err_len, "%s: cannot create", path);
    }
    ok = fprintf(f,
                 "ply\n"
                 "format binary_little_endian 1.0\n"
                 "comment semradiff run: semantic voxel centres, radar frame (x forward, y left, z up), metres\n"
                 "comment labels: 1 ground, 2 tree, 3 pole, 4 wire\n"
                 "element vertex %lu\n"
                 "property float x\n"
                 "property float y\n"
                 "property float z\n"
                 "property uchar label\n"
                 "property uchar red\n"
                 "property uchar green\n"
                 "property uchar blue\n"
                 "end_header\n",
                 (unsigned long)count) > 0;
    for (i = 0; ok && i < count; i++) {
        unsigned char record[16];
        put_f32_le(record, points[i].x);
        put_f32_le(record + 4, points[i].y);
        put_f32_le(record + 8, points[i].z);
        record[12] = (unsigned char)(points[i].label & 0xff); /* `semradiff run` writes `label as u8` */
        class_colour(points[i].label, record + 13);
        ok = fwrite(record, 1, sizeof record, f) == sizeof record;
    }
    if (fclose(f) != 0 || !ok) {
        return fail(err, err_len, "%s: write error", path);
    }
    return 0;
}
