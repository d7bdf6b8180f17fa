// semradiff.hpp: a header-only C++17 RAII wrapper of the semradiff C API.
//
//   semradiff::Model model = semradiff::Model::open("models/tiny-int8.srb");
//   semradiff::Pipeline pipe(model, model.default_limits());   // owns a 64-byte aligned arena
//   pipe.push_frame(cube, pose);              // cube: R * E * A floats, pose: world_from_radar
//   semradiff_stats stats = pipe.infer(seed); // or infer(seed, "cd:2")
//   for (const semradiff_point &p : pipe.points()) { ... }   // valid until the next push/infer/reset
//
// Every failing call throws semradiff::Error, which carries the status and
// the library's message (semradiff_last_error() of the calling thread).
// A Pipeline does not need its Model after construction (the weights are
// copied into its arena). Neither is copyable; both are movable. Threading: one thread at a time per Pipeline (see the
// C API's contract in targets/capi/README.md).
#ifndef SEMRADIFF_HPP
#define SEMRADIFF_HPP

#include <semradiff.h>

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <memory>
#include <new>
#include <stdexcept>
#include <string>
#include <utility>

namespace semradiff {

/// A failed call: its status and the library's message.
class Error : public std::runtime_error {
  public:
    Error(semradiff_status status, const std::string &what)
        : std::runtime_error(what + ": " + semradiff_status_name(status) + ": " + semradiff_last_error()),
          status_(status) {}

    /// The status the call returned.
    semradiff_status status() const noexcept { return status_; }

  private:
    semradiff_status status_;
};

namespace detail {
inline void check(semradiff_status status, const char *what) {
    if (status != SEMRADIFF_OK) {
        throw Error(status, what);
    }
}

struct ModelClose {
    void operator()(semradiff_model *m) const noexcept { semradiff_model_close(m); }
};
struct PipelineDestroy {
    void operator()(semradiff_pipeline *p) const noexcept { semradiff_pipeline_destroy(p); }
};
struct Free {
    void operator()(void *block) const noexcept { std::free(block); }
};
} // namespace detail

/// The points of the last inference: a read-only, span-like view
/// (`semradiff_point`: x, y, z in metres, radar frame; `label` 1..=4).
class Points {
  public:
    Points(const semradiff_point *data, std::size_t size) noexcept : data_(data), size_(size) {}
    const semradiff_point *begin() const noexcept { return data_; }
    const semradiff_point *end() const noexcept { return data_ + size_; }
    const semradiff_point *data() const noexcept { return data_; }
    std::size_t size() const noexcept { return size_; }
    bool empty() const noexcept { return size_ == 0; }
    const semradiff_point &operator[](std::size_t i) const noexcept { return data_[i]; }

  private:
    const semradiff_point *data_;
    std::size_t size_;
};

/// An opened model (weights and configuration).
class Model {
  public:
    /// Opens a model file (`.srb` blob or f32 safetensors).
    static Model open(const std::string &path) {
        semradiff_model *m = nullptr;
        detail::check(semradiff_model_open_path(path.c_str(), &m), path.c_str());
        return Model(m);
    }

    /// Opens a model from `len` bytes (read during the call only).
    static Model open_bytes(const std::uint8_t *bytes, std::size_t len) {
        semradiff_model *m = nullptr;
        detail::check(semradiff_model_open_bytes(bytes, len, &m), "semradiff_model_open_bytes");
        return Model(m);
    }

    /// The cube shape [R, E, A] every pushed frame must have.
    semradiff_cube_shape cube_shape() const {
        semradiff_cube_shape shape{};
        detail::check(semradiff_model_cube_shape(get(), &shape), "semradiff_model_cube_shape");
        return shape;
    }

    /// R * E * A: the floats of one cube.
    std::size_t cube_len() const {
        const semradiff_cube_shape s = cube_shape();
        return static_cast<std::size_t>(s.range_bins) * s.elevation_bins * s.azimuth_bins;
    }

    /// The limits a pipeline gets by default (the model's precision and sizes).
    semradiff_limits default_limits() const {
        semradiff_limits limits{};
        detail::check(semradiff_model_default_limits(get(), &limits), "semradiff_model_default_limits");
        return limits;
    }

    /// The weight precision stored in the file.
    semradiff_precision precision() const {
        semradiff_precision p{};
        detail::check(semradiff_model_precision(get(), &p), "semradiff_model_precision");
        return p;
    }

    /// Semantic classes, class 0 (free) included.
    std::uint32_t classes() const {
        std::uint32_t n = 0;
        detail::check(semradiff_model_classes(get(), &n), "semradiff_model_classes");
        return n;
    }

    /// The C handle (owned by this object).
    const semradiff_model *get() const noexcept { return handle_.get(); }

  private:
    explicit Model(semradiff_model *m) noexcept : handle_(m) {}
    std::unique_ptr<semradiff_model, detail::ModelClose> handle_;
};

/// A pipeline (pre-processing ring, both stages, sampler) in an arena it
/// owns; no allocation after construction.
class Pipeline {
  public:
    /// A pipeline of `model` within `limits` (the model may be closed afterwards).
    Pipeline(const Model &model, const semradiff_limits &limits) {
        std::size_t bytes = 0;
        detail::check(semradiff_pipeline_arena_bytes(model.get(), &limits, &bytes), "semradiff_pipeline_arena_bytes");
        // aligned_alloc wants a multiple of the alignment.
        const std::size_t rounded = bytes == 0 ? 64 : (bytes + 63) / 64 * 64;
        arena_.reset(std::aligned_alloc(64, rounded));
        if (!arena_) {
            throw std::bad_alloc();
        }
        semradiff_pipeline *p = nullptr;
        detail::check(semradiff_pipeline_create(model.get(), &limits, arena_.get(), bytes, &p),
                      "semradiff_pipeline_create");
        handle_.reset(p);
    }

    /// Pushes one frame: `cube_len` floats in [R, E, A] order (C order,
    /// azimuth fastest) and its pose (world_from_radar).
    void push_frame(const float *cube, std::size_t cube_len, const semradiff_pose &pose) {
        detail::check(semradiff_pipeline_push_frame(handle_.get(), cube, cube_len, &pose),
                      "semradiff_pipeline_push_frame");
    }

    /// Infers on the frames in the ring with noise seed `seed` and a
    /// sampler (`nullptr`: the model's own; `cd`, `cd:N`, `edm:N`, ...).
    semradiff_stats infer(std::uint64_t seed, const char *sampler = nullptr) {
        semradiff_stats stats{};
        detail::check(semradiff_pipeline_infer(handle_.get(), seed, sampler, &stats), "semradiff_pipeline_infer");
        return stats;
    }

    /// The points of the last inference (valid until the next push, infer or reset).
    Points points() const {
        const semradiff_point *data = nullptr;
        std::size_t count = 0;
        detail::check(semradiff_pipeline_points(handle_.get(), &data, &count), "semradiff_pipeline_points");
        return Points(data, count);
    }

    /// Empties the ring (a new flight).
    void reset() { detail::check(semradiff_pipeline_reset(handle_.get()), "semradiff_pipeline_reset"); }

    /// Frames in the ring (at most the model's K).
    std::size_t frames() const {
        std::size_t n = 0;
        detail::check(semradiff_pipeline_frames(handle_.get(), &n), "semradiff_pipeline_frames");
        return n;
    }

    Pipeline(Pipeline &&) noexcept = default;
    /// Destroys this pipeline before its arena, then takes `other`'s.
    Pipeline &operator=(Pipeline &&other) noexcept {
        handle_ = std::move(other.handle_);
        arena_ = std::move(other.arena_);
        return *this;
    }

  private:
    // Declared first, destroyed last: the pipeline lives in the arena.
    std::unique_ptr<void, detail::Free> arena_;
    std::unique_ptr<semradiff_pipeline, detail::PipelineDestroy> handle_;
};

} // namespace semradiff

#endif // SEMRADIFF_HPP
