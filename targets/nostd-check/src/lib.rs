//! `semradiff-nostd-check`: a bare-metal consumer of semradiff.
//!
//! This crate exists to be compiled for targets without an operating system
//! (`thumbv7em-none-eabihf`, `aarch64-unknown-none`): it uses the runtime the
//! way board firmware does, with a `static` arena, no heap and no std, so a
//! change that pulls `std` or an allocator into the `no_std` build breaks CI.
//!
//! The one exported function, [`semradiff_nostd_check`], runs the top-q
//! filter of pre-processing (spec step 1) on a small deterministic cube and
//! quantizes the kept powers to int8 with `semradiff-quant`.
#![no_std]
#![no_main]
#![deny(unsafe_op_in_unsafe_fn)]
#![warn(missing_docs)]

use core::sync::atomic::{AtomicBool, Ordering};

use semradiff_quant::{quantize, symmetric_scale};
use semradiff_runtime::arena::{AlignedBuffer, Arena, Plan};
use semradiff_runtime::radar::select::{top_k_bins, Bin, TopKScratch};
use semradiff_runtime::radar::PreprocessConfig;
use semradiff_runtime::Result;

/// Check cube shape R x E x A: small enough for any MCU's flash, large enough
/// (n / 8 >= 256 samples) that `top_k_bins` takes its sampled fast path.
const SHAPE: [usize; 3] = [16, 8, 32];
const BINS: usize = SHAPE[0] * SHAPE[1] * SHAPE[2];

/// Bytes of the static arena; [`plan`] must fit (checked on every call).
const ARENA_BYTES: usize = 16 * 1024;

/// Returned when the runtime reports an error (bad config, arena too small...).
pub const ERR_RUNTIME: usize = usize::MAX;
/// Returned when a kept bin's centre falls outside the sensor's field of view.
pub const ERR_GEOMETRY: usize = usize::MAX - 1;
/// Returned when called again while a call is still running (e.g. from an ISR).
pub const ERR_BUSY: usize = usize::MAX - 2;

/// Deterministic noise-like linear power (LCG, quantised: many ties).
const fn make_cube() -> [f32; BINS] {
    let mut cube = [0.0f32; BINS];
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    let mut i = 0;
    while i < BINS {
        x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        cube[i] = ((x >> 40) % 1000) as f32 * 0.5;
        i += 1;
    }
    cube
}

/// The spherical cube, in flash (`.rodata`) as a board's first frame would be in RAM.
static CUBE: [f32; BINS] = make_cube();

/// The arena memory. Only reached through [`ARENA_BUSY`]'s guard.
static mut ARENA: AlignedBuffer<ARENA_BYTES> = AlignedBuffer::new();
/// Set while a call holds the only reference to [`ARENA`].
static ARENA_BUSY: AtomicBool = AtomicBool::new(false);

/// The tiny preset with its cube shrunk to [`SHAPE`] (same FOV, same q).
fn config() -> PreprocessConfig {
    let mut cfg = PreprocessConfig::tiny();
    cfg.sensor.range.bins = SHAPE[0];
    cfg.sensor.elevation.bins = SHAPE[1];
    cfg.sensor.azimuth.bins = SHAPE[2];
    cfg
}

/// Exactly the bytes [`run`] carves, computed before any memory is touched.
fn plan(scratch: TopKScratch, k: usize) -> Plan {
    let mut plan = Plan::new();
    plan.add::<u32>(scratch.samples).add::<Bin>(scratch.candidates).add::<Bin>(k);
    plan
}

/// Top-q filter of [`CUBE`], then int8 codes of the kept powers into `out`.
/// Returns the kept count, or [`ERR_GEOMETRY`].
fn run(arena: &mut Arena<'_>, out: &mut [i8]) -> Result<usize> {
    let cfg = config();
    cfg.validate()?;
    let k = cfg.points_per_frame();
    let bins = cfg.sensor.bins();
    let scratch = TopKScratch::for_sizes(bins, k);
    let plan = plan(scratch, k);

    let samples = arena.alloc::<u32>("samples", scratch.samples)?;
    let candidates = arena.alloc::<Bin>("candidates", scratch.candidates)?;
    let kept_bins = arena.alloc::<Bin>("kept", k)?;
    if plan.bytes() != arena.high_water() {
        return Ok(ERR_RUNTIME);
    }
    let kept = top_k_bins(&CUBE[..bins], k, samples, candidates, kept_bins, &semradiff_runtime::kernels::Serial)?;
    let kept_bins = &kept_bins[..kept];

    // Every kept bin's centre lies inside the field of view (libm trigonometry).
    let fov = cfg.sensor.fov();
    for b in kept_bins {
        let (r, e, a) = cfg.sensor.unflatten(b.flat as usize);
        if !fov.contains(cfg.sensor.bin_centre_xyz(r, e, a)) {
            return Ok(ERR_GEOMETRY);
        }
    }

    let max = kept_bins.iter().fold(0.0f32, |m, b| m.max(b.power));
    let scale = symmetric_scale(max);
    for (code, b) in out.iter_mut().zip(kept_bins) {
        *code = quantize(b.power, scale);
    }
    Ok(kept)
}

/// Runs the check: keeps the top 2 % of a 16 x 8 x 32 cube (81 bins) in a
/// static arena and writes the int8 codes of their powers, in ascending flat
/// index, to `out[..min(kept, len)]`. Returns the kept count, or one of
/// [`ERR_RUNTIME`], [`ERR_GEOMETRY`], [`ERR_BUSY`].
///
/// # Safety
/// `out` must be null, or valid for writes of `len` bytes and not accessed by
/// anything else for the duration of the call.
#[no_mangle]
pub unsafe extern "C" fn semradiff_nostd_check(out: *mut u8, len: usize) -> usize {
    let out: &mut [i8] = if out.is_null() || len == 0 {
        &mut []
    } else {
        // SAFETY: the caller guarantees `out` is valid for `len` writable bytes
        // and unaliased during this call; i8 has u8's size and alignment.
        unsafe { core::slice::from_raw_parts_mut(out.cast::<i8>(), len) }
    };
    if ARENA_BUSY.swap(true, Ordering::Acquire) {
        return ERR_BUSY;
    }
    // SAFETY: `ARENA_BUSY` was false and is now true, so no other reference to
    // `ARENA` exists; this one is dropped before the flag is cleared below.
    let buffer = unsafe { &mut *core::ptr::addr_of_mut!(ARENA) };
    let result = run(&mut Arena::new(&mut buffer.0), out);
    ARENA_BUSY.store(false, Ordering::Release);
    result.unwrap_or(ERR_RUNTIME)
}

/// Bare metal has nowhere to report a panic; park the core. (The runtime
/// returns typed errors instead of panicking; this is the last resort.)
#[panic_handler]
fn panic(_info: &core::panic::PanicInfo<'_>) -> ! {
    loop {
        core::hint::spin_loop();
    }
}
