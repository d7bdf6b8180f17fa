//! File formats, one module per format.
//!
//! | module | format |
//! |---|---|
//! | [`npy`] | NumPy `.npy` v1.0 / v2.0 (`<f4`, `<i4`, `|u1`, C order) |
//! | [`raw`] | raw little-endian f32 cube `NAME.bin` + JSON sidecar `NAME.json` |
//! | [`cube`] | a directory of spherical cubes (`*.npy` and/or `*.bin`) |
//! | [`tum`] | TUM trajectory text (`t tx ty tz qx qy qz qw`) |
//! | [`ply`] | PLY point clouds (ASCII and binary little endian), column based |
//! | [`sensor_json`] | JSON mirror of the runtime's `PreprocessConfig` |
//! | [`out_dir`] | output directories written atomically (staging + rename) |
//! | [`ros`] | ROS 2 messages in CDR (the node's topics and the bags' records) |
//! | [`bag`] | ROS 2 bags (MCAP): radar cubes and poses in, clouds and poses out |
//!
//! Every error type names the file it is about. Every input file is read
//! through [`read_bounded`]: only regular files (a FIFO or device is refused
//! without blocking), and at most a limit the format or configuration
//! implies (`docs/limits.md`).

pub mod bag;
pub mod cube;
pub mod npy;
pub mod out_dir;
pub mod ply;
pub mod raw;
pub mod read_bounded;
pub mod ros;
pub mod sensor_json;
pub mod tum;

pub use read_bounded::{read_file_bounded, read_to_string_bounded, ReadError};

/// A dense array in C (row-major) order: `data.len()` is the product of `shape`.
#[derive(Clone, Debug, PartialEq)]
pub struct Array<T> {
    /// Extent of every axis, slowest first.
    pub shape: Vec<usize>,
    /// The elements, row-major.
    pub data: Vec<T>,
}

/// Product of `shape`, or `None` on overflow (the empty shape is a scalar: 1).
pub fn element_count(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d))
}

/// A zeroed arena buffer of `bytes` bytes, or an error naming the size
/// when the machine cannot provide it (instead of the allocator's abort):
/// a configuration can plan more memory than the host has. Zeroed pages come
/// from the allocator (`calloc`-like), so a large arena is not written here.
pub fn arena_buffer(bytes: usize) -> anyhow::Result<Vec<u8>> {
    if bytes == 0 {
        return Ok(Vec::new());
    }
    let fail = || {
        anyhow::anyhow!(
            "cannot allocate the planned arena of {bytes} bytes ({:.1} GiB); \
             reduce the grid, q_percent, K or --threads (`semradiff mem` shows the plan)",
            bytes as f64 / (1u64 << 30) as f64
        )
    };
    let layout = std::alloc::Layout::array::<u8>(bytes).map_err(|_| fail())?;
    // SAFETY: `layout` has a non-zero size (bytes > 0).
    let ptr = unsafe { std::alloc::alloc_zeroed(layout) };
    if ptr.is_null() {
        return Err(fail());
    }
    // SAFETY: `ptr` comes from the global allocator with the layout of
    // `bytes` u8s (size `bytes`, align 1), which is what a `Vec<u8>` of
    // capacity `bytes` owns, and all `bytes` bytes are initialised (zero).
    Ok(unsafe { Vec::from_raw_parts(ptr, bytes, bytes) })
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_arena_the_machine_cannot_hold_is_an_error_not_an_abort() {
        let e = super::arena_buffer(usize::MAX).unwrap_err().to_string();
        assert!(e.contains("cannot allocate the planned arena"), "{e}");
        let v = super::arena_buffer(4096).unwrap();
        assert!(v.len() == 4096 && v.iter().all(|&b| b == 0));
        assert!(super::arena_buffer(0).unwrap().is_empty());
    }
}
