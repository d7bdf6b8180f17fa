// main.cpp: run_sequence of examples/c in C++17 with the RAII wrapper
// semradiff.hpp; the same arguments, output lines and PLY bytes:
//
//   run_sequence_cpp MODEL DIR OUTDIR [SEED] [SAMPLER]
//
// The file formats (.npy cubes, TUM poses, PLY points) are the C example's
// sequence_io.c, so both programs read and write exactly the same bytes.
#include "semradiff.hpp"

#include "sequence_io.h"

#include <cerrno>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <iostream>
#include <stdexcept>
#include <string>
#include <vector>

namespace {

// A file error of sequence_io.
struct FileError : std::runtime_error {
    using std::runtime_error::runtime_error;
};

std::string frame_path(const std::string &dir, std::size_t frame, const char *ext) {
    char name[32];
    std::snprintf(name, sizeof name, "/%06lu.%s", static_cast<unsigned long>(frame), ext);
    return dir + name;
}

bool exists(const std::string &path) {
    errno = 0;
    std::FILE *f = std::fopen(path.c_str(), "rb");
    if (f == nullptr) {
        if (errno == ENOENT) {
            return false;
        }
        throw FileError(path + ": cannot open: " + std::strerror(errno));
    }
    std::fclose(f);
    return true;
}

std::vector<semradiff_pose> read_poses(const std::string &path) {
    char err[SEQUENCE_IO_ERROR_BYTES];
    semradiff_pose *poses = nullptr;
    std::size_t count = 0;
    if (tum_read(path.c_str(), &poses, &count, err, sizeof err) != 0) {
        throw FileError(err);
    }
    std::vector<semradiff_pose> out(poses, poses + count);
    std::free(poses);
    return out;
}

// The N of `edm:N` (the arena is sized for N Heun steps), else 0.
unsigned long edm_steps(const char *sampler) {
    if (sampler == nullptr || std::strncmp(sampler, "edm:", 4) != 0 || sampler[4] < '0' || sampler[4] > '9') {
        return 0;
    }
    char *end = nullptr;
    const unsigned long n = std::strtoul(sampler + 4, &end, 10);
    return *end == '\0' && n <= 0xffffffffUL ? n : 0;
}

int run(const std::string &model_path, const std::string &dir, const std::string &out_dir, std::uint64_t seed,
        const char *sampler) {
    const semradiff::Model model = semradiff::Model::open(model_path);
    const semradiff_cube_shape shape = model.cube_shape();
    semradiff_limits limits = model.default_limits();
    limits.threads = 1; // any thread count gives the same bits
    const unsigned long steps = edm_steps(sampler);
    if (steps > limits.max_edm_steps) {
        limits.max_edm_steps = static_cast<std::uint32_t>(steps);
    }
    semradiff::Pipeline pipeline(model, limits);
    const std::vector<semradiff_pose> poses = read_poses(dir + "/poses.tum");
    std::vector<float> cube(model.cube_len());
    char err[SEQUENCE_IO_ERROR_BYTES];

    std::size_t frame = 0;
    for (;; frame++) {
        const std::string path = frame_path(dir, frame, "npy");
        if (!exists(path)) {
            if (frame == 0) {
                throw FileError(path + ": cannot open: " + std::strerror(ENOENT));
            }
            break; // the end of the sequence
        }
        if (frame >= poses.size()) {
            throw FileError(dir + "/poses.tum holds " + std::to_string(poses.size()) + " poses, but " + path +
                            " needs pose " + std::to_string(frame + 1));
        }
        if (npy_read_cube(path.c_str(), shape, cube.data(), cube.size(), err, sizeof err) != 0) {
            throw FileError("frame " + std::to_string(frame) + ": " + err);
        }
        pipeline.push_frame(cube.data(), cube.size(), poses[frame]);
        const semradiff_stats stats = pipeline.infer(seed, sampler);
        const semradiff::Points points = pipeline.points();
        const std::string ply = frame_path(out_dir, frame, "ply");
        if (ply_write_points(ply.c_str(), points.data(), points.size(), err, sizeof err) != 0) {
            throw FileError("frame " + std::to_string(frame) + ": " + err);
        }
        std::printf("frame %lu: M %llu L %llu N %lu, %llu network evaluation(s)\n", static_cast<unsigned long>(frame),
                    static_cast<unsigned long long>(stats.m), static_cast<unsigned long long>(stats.l),
                    static_cast<unsigned long>(points.size()), static_cast<unsigned long long>(stats.evaluations));
    }
    if (frame < poses.size()) {
        std::cerr << "warning: " << dir << "/poses.tum holds " << poses.size() << " poses for " << frame
                  << " cubes; the rest are unused\n";
    }
    std::printf("%lu frames, seed %llu, sampler %s; wrote %s/NNNNNN.ply\n", static_cast<unsigned long>(frame),
                static_cast<unsigned long long>(seed), sampler != nullptr ? sampler : "(the model's)",
                out_dir.c_str());
    return 0;
}

} // namespace

int main(int argc, char **argv) {
    if (argc < 4 || argc > 6) {
        std::cerr << "usage: " << (argc > 0 ? argv[0] : "run_sequence_cpp") << " MODEL DIR OUTDIR [SEED] [SAMPLER]\n";
        return 1;
    }
    unsigned long long seed = 0;
    if (argc > 4) {
        char *end = nullptr;
        errno = 0;
        seed = std::strtoull(argv[4], &end, 10);
        if (argv[4][0] < '0' || argv[4][0] > '9' || errno != 0 || *end != '\0') {
            std::cerr << "error: SEED " << argv[4] << " is not a decimal number below 2^64\n";
            return 1;
        }
    }
    std::printf("semradiff %s (ABI %u, kernels %s)\n", semradiff_version(), static_cast<unsigned>(semradiff_abi_version()),
                semradiff_kernels());
    try {
        return run(argv[1], argv[2], argv[3], seed, argc > 5 ? argv[5] : nullptr);
    } catch (const std::exception &e) {
        std::fflush(stdout);
        std::cerr << "error: " << e.what() << '\n';
        return 1;
    }
}
