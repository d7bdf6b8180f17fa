//! The exception hierarchy and the one place runtime / tool errors become
//! Python exceptions.
//!
//! ```text
//! semradiff.Error               base of everything the package raises
//! ├── InputError                an argument: array dtype / shape, pose, cube values, sampler, no frame yet
//! ├── ModelError                a model: unreadable configuration, weights that do not fit it
//! ├── ArenaTooSmall             the arena (or `arena_limit`) cannot hold the plan
//! └── FileError                 a file or directory: missing, unreadable, refused output path
//! ```
//!
//! Every message is the runtime's or the command line's text (what and
//! where), so a notebook shows what `semradiff` would print.

use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::PyErr;
use semradiff_runtime::Error as RuntimeError;

create_exception!(semradiff, Error, PyException, "Base of every error semradiff raises.");
create_exception!(
    semradiff,
    InputError,
    Error,
    "A bad argument: an array of the wrong dtype, shape or values, a pose, a sampler name, \
     inference before any frame."
);
create_exception!(
    semradiff,
    ModelError,
    Error,
    "A bad model: its configuration, or weights that do not fit it (missing, extra, mis-shaped, non-finite)."
);
create_exception!(
    semradiff,
    ArenaTooSmall,
    Error,
    "The arena cannot hold what the plan needs (a `Pipeline` with `arena_limit` below `arena_bytes`)."
);
create_exception!(
    semradiff,
    FileError,
    Error,
    "A file or directory: missing, unreadable, not a regular file, or a refused output path."
);

/// What a call was working on when it failed: the exception it raises
/// unless the error itself says otherwise (an I/O error is a
/// [`FileError`], a full arena [`ArenaTooSmall`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Arguments and data.
    Input,
    /// A model.
    Model,
    /// Files.
    File,
}

/// `e` (with its context chain, `{:#}`) as the exception of `kind`.
pub fn raise(kind: Kind, e: anyhow::Error) -> PyErr {
    let msg = format!("{e:#}");
    for cause in e.chain() {
        if let Some(r) = cause.downcast_ref::<RuntimeError>() {
            if matches!(r, RuntimeError::ArenaTooSmall { .. }) {
                return ArenaTooSmall::new_err(msg);
            }
        }
        if cause.downcast_ref::<std::io::Error>().is_some() {
            return FileError::new_err(msg);
        }
    }
    match kind {
        Kind::Input => InputError::new_err(msg),
        Kind::Model => ModelError::new_err(msg),
        Kind::File => FileError::new_err(msg),
    }
}

/// A runtime error while `context` (e.g. "pushing the frame") as its
/// exception: a full arena is [`ArenaTooSmall`], weights or a
/// configuration that do not fit are [`ModelError`], the rest
/// [`InputError`].
pub fn runtime(context: &str, e: RuntimeError) -> PyErr {
    let msg = format!("{context}: {e}");
    match e {
        RuntimeError::ArenaTooSmall { .. } => ArenaTooSmall::new_err(msg),
        RuntimeError::WeightMismatch { .. } | RuntimeError::WeightRead { .. } | RuntimeError::BadConfig { .. } => {
            ModelError::new_err(msg)
        }
        _ => InputError::new_err(msg),
    }
}

/// An [`InputError`] with `msg`.
pub fn input(msg: impl Into<String>) -> PyErr {
    InputError::new_err(msg.into())
}
