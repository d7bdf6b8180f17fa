//! Models: a configuration and a weight source, opened from bytes or a
//! path. The handle is allocated by the library (`semradiff_model_open_*`,
//! std) or placed in caller storage (`semradiff_model_init`, both builds).
//!
//! - std: `open_bytes` / `open_path` go through the tools' `ModelFile` (blob
//!   or f32 safetensors, the configuration JSON, stray tensor names and
//!   non-finite weights refused), so a model `semradiff run` refuses is
//!   refused here with the same message. `init` reads a blob in place (zero
//!   copy, the same checks) and copies a safetensors file.
//! - no_std: `init` only, blobs only, the configuration of the runtime
//!   preset the header names (`semradiff_quant::blob::preset_of`).

use crate::guard;
use crate::status::{fail, semradiff_status, Outcome};
use crate::types::{semradiff_cube_shape, semradiff_limits, semradiff_precision};
use core::ffi::c_char;
use semradiff_quant::blob::{Blob, BlobError, BlobWeights, MAGIC};
use semradiff_runtime::ptv3::weights::WeightSource;
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::semradiff::model::ModelConfig;
use semradiff_runtime::semradiff::sampler::SamplerKind;

/// Alignment of model storage and of a blob read in place, bytes.
pub const SEMRADIFF_STORAGE_ALIGN: usize = 64;

/// An opened model (opaque in C): configuration, weights and the precision
/// they are stored in.
pub struct semradiff_model {
    config: ModelConfig,
    weights: Weights,
    precision: Precision,
    /// Allocated by `semradiff_model_open_*` (freed at close) rather than
    /// placed in caller storage.
    boxed: bool,
}

enum Weights {
    /// A blob read in place; the caller keeps its bytes valid until close.
    Blob(BlobWeights<'static>),
    /// A model file the library holds (copied bytes).
    #[cfg(feature = "std")]
    File(std::boxed::Box<semradiff_tools::model_io::ModelFile>),
}

impl semradiff_model {
    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The weights.
    pub fn weights(&self) -> &dyn WeightSource {
        match &self.weights {
            Weights::Blob(b) => b,
            #[cfg(feature = "std")]
            Weights::File(f) => &**f,
        }
    }

    /// The precision `SEMRADIFF_PRECISION_MODEL` resolves to.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The limits `semradiff_model_default_limits` gives.
    pub fn default_limits(&self) -> semradiff_limits {
        let edm = match self.config.sampler {
            SamplerKind::EdmHeun { steps } => steps,
            SamplerKind::Consistency(_) => 1,
        };
        semradiff_limits {
            max_voxels: self.config.max_voxels() as u64,
            threads: 1,
            max_edm_steps: u32::try_from(edm).unwrap_or(u32::MAX),
            precision: semradiff_precision::SEMRADIFF_PRECISION_MODEL as u32,
        }
    }
}

/// `&*ptr`, or `SEMRADIFF_ERR_NULL` naming `what`.
///
/// # Safety
/// A non-null `ptr` must point to a live `T` that nothing mutates meanwhile.
pub unsafe fn arg<'a, T>(ptr: *const T, what: &str) -> Outcome<&'a T> {
    // SAFETY: non-null is checked here; liveness is the caller's contract.
    unsafe { ptr.as_ref() }.ok_or_else(|| fail!(SEMRADIFF_ERR_NULL, "`{what}` is NULL"))
}

/// `&mut *ptr`, or `SEMRADIFF_ERR_NULL` naming `what`.
///
/// # Safety
/// A non-null `ptr` must point to a live `T` that nothing else accesses meanwhile.
pub unsafe fn arg_mut<'a, T>(ptr: *mut T, what: &str) -> Outcome<&'a mut T> {
    // SAFETY: non-null is checked here; exclusivity is the caller's contract.
    unsafe { ptr.as_mut() }.ok_or_else(|| fail!(SEMRADIFF_ERR_NULL, "`{what}` is NULL"))
}

/// `len` bytes at `ptr` as a slice, or `SEMRADIFF_ERR_NULL`.
///
/// # Safety
/// A non-null `ptr` must be valid for reads of `len` bytes for `'a`.
unsafe fn bytes_arg<'a>(ptr: *const u8, len: usize, what: &str) -> Outcome<&'a [u8]> {
    if ptr.is_null() {
        return Err(fail!(SEMRADIFF_ERR_NULL, "`{what}` is NULL"));
    }
    // SAFETY: non-null, and the caller promises `len` readable bytes that
    // stay unchanged for `'a`.
    Ok(unsafe { core::slice::from_raw_parts(ptr, len) })
}

fn blob_error(e: BlobError) -> crate::status::Failed {
    match e {
        BlobError::Misaligned => {
            fail!(SEMRADIFF_ERR_MISALIGNED, "invalid blob: {e} (a blob is read in place: give 64-byte aligned bytes)")
        }
        _ => fail!(SEMRADIFF_ERR_MODEL, "invalid blob: {e}"),
    }
}

/// A blob read in place (zero copy): the checks `ModelFile` makes on a blob.
#[cfg(feature = "std")]
fn model_from_blob(bytes: &'static [u8]) -> Outcome<semradiff_model> {
    use semradiff_tools::model_io::{config, file::check_teacher, file::check_tensors};
    let blob = Blob::parse(bytes).map_err(blob_error)?;
    let parsed = config::parse(blob.config()).map_err(|e| fail!(SEMRADIFF_ERR_MODEL, "blob configuration: {e}"))?;
    let weights = BlobWeights::new(blob);
    check_tensors(&weights).map_err(|e| fail!(SEMRADIFF_ERR_MODEL, "{e:#}"))?;
    check_teacher(&parsed.config, &weights).map_err(|e| fail!(SEMRADIFF_ERR_MODEL, "{e:#}"))?;
    let precision = weights.precision();
    Ok(semradiff_model { config: parsed.config, weights: Weights::Blob(weights), precision, boxed: false })
}

/// A blob read in place (zero copy), configured by the runtime preset its
/// header names.
#[cfg(not(feature = "std"))]
fn model_from_blob(bytes: &'static [u8]) -> Outcome<semradiff_model> {
    let blob = Blob::parse(bytes).map_err(blob_error)?;
    let Some(config) = semradiff_quant::blob::preset_config_of(&blob) else {
        return Err(fail!(
            SEMRADIFF_ERR_UNSUPPORTED,
            "the blob's configuration names no runtime preset (\"format\":\"semradiff-model\", \"version\":1 or 2, \
             \"preset\": one of {:?}; version 2 with \"entry\":\"cpe-input\", a consistency student, an edm \
             teacher if any); the no_std build runs presets only: use a preset model or the std build",
            semradiff_quant::blob::PRESETS
        ));
    };
    let weights = BlobWeights::new(blob);
    let precision = weights.precision();
    Ok(semradiff_model { config, weights: Weights::Blob(weights), precision, boxed: false })
}

/// A model file image the library keeps (std: `ModelFile::from_bytes`).
#[cfg(feature = "std")]
fn model_from_file(file: semradiff_tools::model_io::ModelFile) -> semradiff_model {
    let config = file.config().clone();
    let precision = file.precision();
    semradiff_model { config, weights: Weights::File(std::boxed::Box::new(file)), precision, boxed: false }
}

#[cfg(not(feature = "std"))]
/// Whether `bytes` look like a safetensors file (an 8-byte header length,
/// then the JSON header's `{`).
fn looks_like_safetensors(bytes: &[u8]) -> bool {
    bytes.get(8) == Some(&b'{')
}

/// Bytes of storage `semradiff_model_init` needs for a model handle (its
/// start 64-byte aligned). Constant for a build of the library.
#[no_mangle]
pub extern "C" fn semradiff_model_storage_bytes() -> usize {
    core::mem::size_of::<semradiff_model>()
}

/// Opens a model from `len` bytes at `bytes` into caller `storage` (at
/// least `semradiff_model_storage_bytes()` bytes, 64-byte aligned) and
/// writes the handle (which points into `storage`) to `*out`.
///
/// A blob is read in place (zero copy): `bytes` must start 64-byte aligned
/// (else `SEMRADIFF_ERR_MISALIGNED`) and stay valid and unchanged until
/// `semradiff_model_close`. std: an f32 safetensors file is accepted too
/// and copied (bytes need no alignment then). no_std: blobs whose header
/// names a runtime preset only (`SEMRADIFF_ERR_UNSUPPORTED` otherwise).
/// Errors: NULL, MISALIGNED, TOO_SMALL (storage), MODEL, UNSUPPORTED; on
/// any error after the NULL checks `*out` is NULL.
///
/// # Safety
/// `storage` must be writable for `storage_len` bytes and `bytes` readable
/// for `len` bytes, both until `semradiff_model_close`; `out` must be
/// writable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_model_init(
    storage: *mut core::ffi::c_void,
    storage_len: usize,
    bytes: *const u8,
    len: usize,
    out: *mut *mut semradiff_model,
) -> semradiff_status {
    guard::run("semradiff_model_init", || {
        // SAFETY: `out` is the caller's writable pointer (or NULL, refused).
        let out = unsafe { arg_mut(out, "out") }?;
        *out = core::ptr::null_mut();
        if storage.is_null() {
            return Err(fail!(SEMRADIFF_ERR_NULL, "`storage` is NULL"));
        }
        // SAFETY: the caller keeps `bytes` readable and unchanged until close.
        let bytes: &'static [u8] = unsafe { bytes_arg(bytes, len, "bytes") }?;
        let need = semradiff_model_storage_bytes();
        if !(storage as usize).is_multiple_of(SEMRADIFF_STORAGE_ALIGN) {
            return Err(fail!(SEMRADIFF_ERR_MISALIGNED, "`storage` at {storage:p} is not 64-byte aligned"));
        }
        if storage_len < need {
            return Err(fail!(
                SEMRADIFF_ERR_TOO_SMALL,
                "`storage` has {storage_len} bytes, semradiff_model_storage_bytes() = {need} needed"
            ));
        }
        let model = if bytes.starts_with(&MAGIC) {
            if !(bytes.as_ptr() as usize).is_multiple_of(SEMRADIFF_STORAGE_ALIGN) {
                return Err(fail!(
                    SEMRADIFF_ERR_MISALIGNED,
                    "`bytes` at {:p} is not 64-byte aligned (a blob is read in place; copy it to an aligned \
                     buffer{})",
                    bytes.as_ptr(),
                    if cfg!(feature = "std") { " or use semradiff_model_open_bytes" } else { "" }
                ));
            }
            model_from_blob(bytes)?
        } else {
            model_from_other(bytes)?
        };
        let slot = storage.cast::<semradiff_model>();
        // SAFETY: `slot` is non-null, 64-byte aligned (a multiple of the
        // handle's alignment, which is at most 16) and has room for the
        // handle (checked above); the caller gives the storage to the
        // library until close, which drops the handle in place.
        unsafe { slot.write(model) };
        *out = slot;
        Ok(())
    })
}

#[cfg(feature = "std")]
fn model_from_other(bytes: &[u8]) -> Outcome<semradiff_model> {
    semradiff_tools::model_io::ModelFile::from_bytes(bytes.to_vec())
        .map(model_from_file)
        .map_err(|e| fail!(SEMRADIFF_ERR_MODEL, "{e:#}"))
}

#[cfg(not(feature = "std"))]
fn model_from_other(bytes: &[u8]) -> Outcome<semradiff_model> {
    if looks_like_safetensors(bytes) {
        Err(fail!(SEMRADIFF_ERR_UNSUPPORTED, "safetensors models need the std build (export a blob for no_std)"))
    } else {
        Err(fail!(SEMRADIFF_ERR_MODEL, "invalid blob: {}", BlobError::BadMagic))
    }
}

/// Opens a model from `len` bytes at `bytes` (a blob or, std, an f32
/// safetensors file; any alignment: the bytes are copied, and may be freed
/// right after) and writes a library-allocated handle to `*out`.
/// no_std: `SEMRADIFF_ERR_UNSUPPORTED` (use `semradiff_model_init`).
/// Errors: NULL, MODEL, UNSUPPORTED (`*out` NULL on error).
///
/// # Safety
/// `bytes` must be readable for `len` bytes during the call; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_model_open_bytes(
    bytes: *const u8,
    len: usize,
    out: *mut *mut semradiff_model,
) -> semradiff_status {
    guard::run("semradiff_model_open_bytes", || {
        // SAFETY: `out` is the caller's writable pointer (or NULL, refused).
        let out = unsafe { arg_mut(out, "out") }?;
        *out = core::ptr::null_mut();
        // SAFETY: the caller gives `len` readable bytes for the call.
        let bytes = unsafe { bytes_arg(bytes, len, "bytes") }?;
        *out = boxed(open_bytes(bytes)?)?;
        Ok(())
    })
}

#[cfg(feature = "std")]
fn open_bytes(bytes: &[u8]) -> Outcome<semradiff_model> {
    semradiff_tools::model_io::ModelFile::from_bytes(bytes.to_vec())
        .map(model_from_file)
        .map_err(|e| fail!(SEMRADIFF_ERR_MODEL, "{e:#}"))
}

#[cfg(not(feature = "std"))]
fn open_bytes(_bytes: &[u8]) -> Outcome<semradiff_model> {
    Err(fail!(SEMRADIFF_ERR_UNSUPPORTED, "copying a model needs the std build; use semradiff_model_init"))
}

#[cfg(feature = "std")]
fn boxed(mut model: semradiff_model) -> Outcome<*mut semradiff_model> {
    model.boxed = true;
    Ok(std::boxed::Box::into_raw(std::boxed::Box::new(model)))
}

#[cfg(not(feature = "std"))]
fn boxed(_model: semradiff_model) -> Outcome<*mut semradiff_model> {
    Err(fail!(SEMRADIFF_ERR_UNSUPPORTED, "library-allocated models need the std build; use semradiff_model_init"))
}

/// Opens the model file at `path` (NUL-terminated UTF-8; a blob or an f32
/// safetensors file, read whole, at most 2 GiB, regular files only) and
/// writes a library-allocated handle to `*out`. std only
/// (`SEMRADIFF_ERR_UNSUPPORTED` without it). Errors: NULL, ARGUMENT (not
/// UTF-8), IO (cannot be read), MODEL, UNSUPPORTED (`*out` NULL on error).
///
/// # Safety
/// `path` must be a NUL-terminated string; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_model_open_path(
    path: *const c_char,
    out: *mut *mut semradiff_model,
) -> semradiff_status {
    guard::run("semradiff_model_open_path", || {
        // SAFETY: `out` is the caller's writable pointer (or NULL, refused).
        let out = unsafe { arg_mut(out, "out") }?;
        *out = core::ptr::null_mut();
        // SAFETY: the caller passes a NUL-terminated string (or NULL, refused).
        let path = unsafe { c_str(path, "path") }?;
        *out = boxed(open_path(path)?)?;
        Ok(())
    })
}

/// A NUL-terminated UTF-8 argument as `&str`: NULL -> NULL, not UTF-8 -> ARGUMENT.
///
/// # Safety
/// A non-null `ptr` must point to a NUL-terminated string alive for `'a`.
pub unsafe fn c_str<'a>(ptr: *const c_char, what: &str) -> Outcome<&'a str> {
    if ptr.is_null() {
        return Err(fail!(SEMRADIFF_ERR_NULL, "`{what}` is NULL"));
    }
    // SAFETY: non-null and NUL-terminated (the caller's contract).
    let c = unsafe { core::ffi::CStr::from_ptr(ptr) };
    c.to_str().map_err(|e| fail!(SEMRADIFF_ERR_ARGUMENT, "`{what}` is not UTF-8 (byte {})", e.valid_up_to()))
}

#[cfg(feature = "std")]
fn open_path(path: &str) -> Outcome<semradiff_model> {
    use semradiff_tools::io::read_bounded::{read_file_bounded, MAX_MODEL_BYTES};
    let p = std::path::Path::new(path);
    let bytes = read_file_bounded(p, "a model file", MAX_MODEL_BYTES)
        .map_err(|e| fail!(SEMRADIFF_ERR_IO, "cannot read the model {path}: {e}"))?;
    semradiff_tools::model_io::ModelFile::from_bytes(bytes)
        .map(model_from_file)
        .map_err(|e| fail!(SEMRADIFF_ERR_MODEL, "model {path}: {e:#}"))
}

#[cfg(not(feature = "std"))]
fn open_path(_path: &str) -> Outcome<semradiff_model> {
    Err(fail!(SEMRADIFF_ERR_UNSUPPORTED, "opening a path needs the std build; use semradiff_model_init"))
}

/// Closes a model: frees a library-allocated handle, or drops one placed by
/// `semradiff_model_init` (the storage and the bytes are the caller's to
/// free afterwards). NULL is a no-op. Pipelines created from the model do
/// not refer to it (their weights are in their arena).
///
/// # Safety
/// `model` must be NULL or a handle from `semradiff_model_init` /
/// `semradiff_model_open_*` not closed before.
#[no_mangle]
pub unsafe extern "C" fn semradiff_model_close(model: *mut semradiff_model) {
    let _ = guard::run("semradiff_model_close", || {
        if model.is_null() {
            return Ok(());
        }
        // SAFETY: a live handle (the caller's contract), read before it is freed.
        let is_boxed = unsafe { (*model).boxed };
        if is_boxed {
            close_boxed(model);
        } else {
            // SAFETY: placed by `semradiff_model_init` with `write`; dropped
            // once here, the caller's storage itself is not freed.
            unsafe { core::ptr::drop_in_place(model) };
        }
        Ok(())
    });
}

#[cfg(feature = "std")]
fn close_boxed(model: *mut semradiff_model) {
    // SAFETY: `boxed` handles come from `Box::into_raw` in `boxed`, and the
    // caller closes each handle once.
    drop(unsafe { std::boxed::Box::from_raw(model) });
}

#[cfg(not(feature = "std"))]
fn close_boxed(_model: *mut semradiff_model) {
    // No boxed handle exists without std (`boxed` refuses to make one).
}

/// Writes the R x E x A shape of the cube `semradiff_pipeline_push_frame`
/// takes for `model` to `*out`. Errors: NULL.
///
/// # Safety
/// `model` must be a live handle or NULL; `out` writable or NULL.
#[no_mangle]
pub unsafe extern "C" fn semradiff_model_cube_shape(
    model: *const semradiff_model,
    out: *mut semradiff_cube_shape,
) -> semradiff_status {
    guard::run("semradiff_model_cube_shape", || {
        // SAFETY: live handle / writable out (the caller's contract), NULL refused.
        let (m, out) = unsafe { (arg(model, "model")?, arg_mut(out, "out")?) };
        let s = &m.config.preprocess.sensor;
        let u = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        *out = semradiff_cube_shape {
            range_bins: u(s.range.bins),
            elevation_bins: u(s.elevation.bins),
            azimuth_bins: u(s.azimuth.bins),
        };
        Ok(())
    })
}

/// Writes `model`'s usual limits to `*out`: `max_voxels` = the
/// configuration's M, `threads` 1, `max_edm_steps` = what the model's
/// default sampler needs (1 for consistency sampling), precision
/// `SEMRADIFF_PRECISION_MODEL`. Errors: NULL.
///
/// # Safety
/// `model` must be a live handle or NULL; `out` writable or NULL.
#[no_mangle]
pub unsafe extern "C" fn semradiff_model_default_limits(
    model: *const semradiff_model,
    out: *mut semradiff_limits,
) -> semradiff_status {
    guard::run("semradiff_model_default_limits", || {
        // SAFETY: live handle / writable out (the caller's contract), NULL refused.
        let (m, out) = unsafe { (arg(model, "model")?, arg_mut(out, "out")?) };
        *out = m.default_limits();
        Ok(())
    })
}

/// Writes the precision `SEMRADIFF_PRECISION_MODEL` resolves to for
/// `model` (a blob's stored dtype, F32 for safetensors) to `*out`.
/// Errors: NULL.
///
/// # Safety
/// `model` must be a live handle or NULL; `out` writable or NULL.
#[no_mangle]
pub unsafe extern "C" fn semradiff_model_precision(
    model: *const semradiff_model,
    out: *mut semradiff_precision,
) -> semradiff_status {
    guard::run("semradiff_model_precision", || {
        // SAFETY: live handle / writable out (the caller's contract), NULL refused.
        let (m, out) = unsafe { (arg(model, "model")?, arg_mut(out, "out")?) };
        *out = semradiff_precision::of(m.precision);
        Ok(())
    })
}

/// Writes the number of classes S of `model` (free space, label 0,
/// included; 5 for the presets) to `*out`. Errors: NULL.
///
/// # Safety
/// `model` must be a live handle or NULL; `out` writable or NULL.
#[no_mangle]
pub unsafe extern "C" fn semradiff_model_classes(model: *const semradiff_model, out: *mut u32) -> semradiff_status {
    guard::run("semradiff_model_classes", || {
        // SAFETY: live handle / writable out (the caller's contract), NULL refused.
        let (m, out) = unsafe { (arg(model, "model")?, arg_mut(out, "out")?) };
        *out = u32::try_from(m.config.classes).unwrap_or(u32::MAX);
        Ok(())
    })
}
