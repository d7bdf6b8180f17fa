//! numpy arrays in and out: the dtype, shape and memory-order rules of
//! every array argument, in one place.
//!
//! - **dtype**: exactly the documented one (`float32` cubes and features);
//!   another dtype is an [`InputError`](crate::errors::InputError) naming
//!   the argument, the dtype found and the conversion to write. Nothing is
//!   rounded silently (a float64 cube would lose bits the user did not see).
//!   Integer coordinates are the exception: any integer dtype is taken and
//!   range-checked into int32 ([`i32_rows3`]), because PyTorch gives int64.
//! - **shape**: checked against what the call needs; the message gives both.
//! - **memory order**: a C-contiguous array is read in place; any other
//!   (a slice, a transpose, Fortran order) is copied once into C order first,
//!   so the values are those numpy shows at `a[i, j, k]`.

use crate::errors::input;
use numpy::{
    dtype, Element, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use std::borrow::Cow;

/// `obj` as a read-only array of `T` (`T`'s numpy name `expected`), or an
/// InputError naming `what`.
pub fn typed<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    what: &str,
    expected: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let py = obj.py();
    let Ok(arr) = obj.cast::<PyUntypedArray>() else {
        let ty = obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into());
        return Err(input(format!("`{what}` must be a numpy.ndarray of {expected}, got a {ty}")));
    };
    let found = arr.dtype();
    if !found.is_equiv_to(&dtype::<T>(py)) {
        return Err(input(format!(
            "`{what}` has dtype {found}, expected {expected} (convert with `.astype(numpy.{expected})`)"
        )));
    }
    Ok(obj.cast::<PyArrayDyn<T>>()?.readonly())
}

/// The values of `a` in C (row-major) order: borrowed when `a` is
/// C-contiguous, else one copy.
pub fn c_order<'a, T: Element + Copy>(a: &'a PyReadonlyArrayDyn<'_, T>) -> Cow<'a, [T]> {
    if a.is_c_contiguous() {
        if let Ok(s) = a.as_slice() {
            return Cow::Borrowed(s);
        }
    }
    Cow::Owned(a.as_array().iter().copied().collect())
}

/// Checks that `shape` is `want` (`None` = any length on that axis).
pub fn check_shape(what: &str, shape: &[usize], want: &[Option<usize>]) -> PyResult<()> {
    let ok = shape.len() == want.len() && shape.iter().zip(want).all(|(s, w)| w.is_none_or(|w| *s == w));
    if ok {
        return Ok(());
    }
    let w: Vec<String> = want.iter().map(|w| w.map_or("N".to_string(), |v| v.to_string())).collect();
    Err(input(format!("`{what}` has shape {shape:?}, expected [{}]", w.join(", "))))
}

/// An `N x 3` array of any integer dtype as int32 rows; values outside
/// int32 are an InputError with the flat index.
pub fn i32_rows3(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[i32; 3]>> {
    let np = obj.py().import("numpy")?;
    let is_int = obj.cast::<PyUntypedArray>().is_ok_and(|a| {
        let kind = a.dtype().kind();
        kind == b'i' || kind == b'u'
    });
    if !is_int {
        let found = obj.getattr("dtype").map(|d| d.to_string()).unwrap_or_else(|_| "no dtype".into());
        return Err(input(format!("`{what}` must be a numpy.ndarray of an integer dtype (int32), got {found}")));
    }
    let wide = np.call_method1("asarray", (obj, "int64"))?;
    let a = wide.cast::<PyArrayDyn<i64>>()?.readonly();
    check_shape(what, a.shape(), &[None, Some(3)])?;
    let v = c_order(&a);
    let mut rows = Vec::with_capacity(v.len() / 3);
    for (r, c) in v.chunks_exact(3).enumerate() {
        let mut row = [0i32; 3];
        for (k, (o, &x)) in row.iter_mut().zip(c).enumerate() {
            *o = i32::try_from(x)
                .map_err(|_| input(format!("`{what}` holds {x} at flat index {}: outside int32", r * 3 + k)))?;
        }
        rows.push(row);
    }
    Ok(rows)
}

/// A new `rows x cols` array holding `v` (row-major).
pub fn matrix<'py, T: Element>(py: Python<'py>, v: Vec<T>, rows: usize, cols: usize) -> PyResult<Bound<'py, PyAny>> {
    Ok(numpy::PyArray1::from_vec(py, v).reshape([rows, cols])?.into_any())
}
