//! A directory of spherical cubes: every `*.npy` file ([`super::npy`], dtype
//! `<f4`) and every `*.bin` file with its `.json` sidecar ([`super::raw`]),
//! taken in file-name order (byte-wise; zero-pad frame numbers:
//! `000000.npy`, `000001.bin`, ...). Both kinds may be mixed. Extensions are
//! matched exactly (lower case); other files and sub-directories are ignored.
//! Two cube files with the same stem (`000003.npy` and `000003.bin`) are an
//! error, as they are almost certainly the same frame twice.

use super::npy::{self, Dtype, NpyError, NpyErrorKind};
use super::raw::{self, RawError};
use super::Array;
use std::path::{Path, PathBuf};

/// How a cube file is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CubeFormat {
    /// `.npy`, `<f4`.
    Npy,
    /// `.bin` + `.json` sidecar.
    Raw,
}

/// One cube file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CubeFile {
    /// Its path (the `.bin` for raw cubes).
    pub path: PathBuf,
    /// Its format.
    pub format: CubeFormat,
}

/// What can go wrong with a cube directory or file.
#[derive(Debug, thiserror::Error)]
pub enum CubeError {
    /// The directory could not be listed.
    #[error("{}: cannot list the cube directory: {error}", dir.display())]
    ReadDir {
        /// The directory.
        dir: PathBuf,
        /// Why.
        error: std::io::Error,
    },
    /// No `*.npy` or `*.bin` file in the directory.
    #[error("{}: no cube files (*.npy, or *.bin with a .json sidecar)", .0.display())]
    NoCubes(PathBuf),
    /// Two cube files share a stem.
    #[error("{} and {} are the same frame in two formats; keep one", first.display(), second.display())]
    SameStem {
        /// The first in name order.
        first: PathBuf,
        /// The second.
        second: PathBuf,
    },
    /// An `.npy` cube is unreadable or malformed.
    #[error(transparent)]
    Npy(#[from] NpyError),
    /// A raw cube is unreadable or malformed.
    #[error(transparent)]
    Raw(#[from] RawError),
}

/// Lists the cube files of `dir`, sorted by file name.
pub fn list(dir: &Path) -> Result<Vec<CubeFile>, CubeError> {
    let read_dir_err = |error| CubeError::ReadDir { dir: dir.to_path_buf(), error };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(read_dir_err)? {
        let entry = entry.map_err(read_dir_err)?;
        let path = entry.path();
        let format = match path.extension().and_then(|e| e.to_str()) {
            Some("npy") => CubeFormat::Npy,
            Some("bin") => CubeFormat::Raw,
            _ => continue,
        };
        // Symlinks are followed; a dangling one is kept so that it is reported.
        if std::fs::metadata(&path).is_ok_and(|m| m.is_dir()) {
            continue;
        }
        files.push(CubeFile { path, format });
    }
    if files.is_empty() {
        return Err(CubeError::NoCubes(dir.to_path_buf()));
    }
    files.sort_by(|a, b| a.path.file_name().cmp(&b.path.file_name()));
    let mut stems: Vec<(&std::ffi::OsStr, &Path)> =
        files.iter().filter_map(|f| Some((f.path.file_stem()?, f.path.as_path()))).collect();
    stems.sort();
    if let Some(w) = stems.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(CubeError::SameStem { first: w[0].1.to_path_buf(), second: w[1].1.to_path_buf() });
    }
    Ok(files)
}

impl CubeFile {
    /// The file name, for messages and records.
    pub fn name(&self) -> String {
        self.path.file_name().map_or_else(|| self.path.display().to_string(), |n| n.to_string_lossy().into_owned())
    }

    /// Checks the header (and the file length against it) without reading
    /// the data; returns the shape. An `.npy` cube must be `<f4`.
    pub fn shape(&self) -> Result<Vec<usize>, CubeError> {
        match self.format {
            CubeFormat::Npy => {
                let h = npy::read_header(&self.path)?;
                if h.dtype != Dtype::F32 {
                    let kind = NpyErrorKind::WrongDtype { expected: Dtype::F32.descr(), found: h.dtype.descr() };
                    return Err(NpyError { path: self.path.clone(), kind }.into());
                }
                Ok(h.shape)
            }
            CubeFormat::Raw => Ok(raw::read_header(&self.path)?),
        }
    }

    /// Reads the cube.
    pub fn load(&self) -> Result<Array<f32>, CubeError> {
        match self.format {
            CubeFormat::Npy => Ok(npy::read::<f32>(&self.path)?),
            CubeFormat::Raw => Ok(raw::read_f32(&self.path)?),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_sorted_mixed_and_checks() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        npy::write(&d.join("000002.npy"), &[1, 2], &[1.0f32, 2.0]).unwrap();
        raw::write_f32(&d.join("000001.bin"), &[1, 2], &[3.0, 4.0]).unwrap();
        npy::write(&d.join("000000.npy"), &[1, 2], &[5i32, 6]).unwrap();
        std::fs::write(d.join("notes.txt"), "x").unwrap();
        std::fs::create_dir(d.join("sub.npy")).unwrap();
        let files = list(d).unwrap();
        let names: Vec<String> = files.iter().map(CubeFile::name).collect();
        assert_eq!(names, ["000000.npy", "000001.bin", "000002.npy"]);
        assert_eq!(files[1].format, CubeFormat::Raw);
        assert!(matches!(
            files[0].shape(),
            Err(CubeError::Npy(NpyError { kind: NpyErrorKind::WrongDtype { .. }, .. }))
        ));
        assert_eq!(files[1].shape().unwrap(), vec![1, 2]);
        assert_eq!(files[1].load().unwrap().data, [3.0, 4.0]);
        assert_eq!(files[2].load().unwrap().data, [1.0, 2.0]);

        raw::write_f32(&d.join("000002.bin"), &[1], &[0.0]).unwrap();
        let e = list(d).unwrap_err();
        assert!(matches!(e, CubeError::SameStem { .. }) && e.to_string().contains("000002.bin"), "{e}");
    }

    /// Runs `f` on a thread; fails if it takes more than 10 s (a blocked FIFO open).
    #[cfg(unix)]
    fn within_seconds<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(f());
        });
        rx.recv_timeout(std::time::Duration::from_secs(10)).expect("blocked for more than 10 s")
    }

    #[cfg(unix)]
    #[test]
    fn fifos_and_oversized_cubes_are_refused_without_blocking_or_reading() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().to_path_buf();
        let fifo = |p: &Path| assert!(std::process::Command::new("mkfifo").arg(p).status().unwrap().success());
        // A FIFO as an .npy cube, as a raw .bin and as a raw cube's sidecar.
        fifo(&d.join("000000.npy"));
        fifo(&d.join("000001.bin"));
        std::fs::write(d.join("000001.json"), r#"{"shape": [1, 2], "dtype": "f32", "order": "C"}"#).unwrap();
        raw::write_f32(&d.join("000002.bin"), &[1, 2], &[3.0, 4.0]).unwrap();
        std::fs::remove_file(d.join("000002.json")).unwrap();
        fifo(&d.join("000002.json"));
        let files = list(&d).unwrap();
        let (shapes, loads) = within_seconds(move || {
            let shapes: Vec<String> = files.iter().map(|f| f.shape().unwrap_err().to_string()).collect();
            let loads: Vec<String> = files.iter().map(|f| f.load().unwrap_err().to_string()).collect();
            (shapes, loads)
        });
        for (e, name) in shapes.iter().chain(&loads).zip(["000000.npy", "000001.bin", "000002.json"].iter().cycle()) {
            assert!(e.contains(name) && e.contains("FIFO"), "{name}: {e}");
        }
        // An .npy whose header states more than the array limit: refused
        // from its header and length, the (sparse) data never read.
        let dir = tempfile::tempdir().unwrap();
        let big = dir.path().join("big.npy");
        let n = (crate::io::read_bounded::MAX_ARRAY_BYTES / 4 + 1) as usize;
        let header = &npy::encode::<f32>(&[n, 0], &[]).unwrap();
        let text = String::from_utf8_lossy(header).replace(&format!("({n}, 0)"), &format!("({n}, 1)"));
        let mut bytes = text.into_bytes();
        bytes.truncate(header.len());
        std::fs::write(&big, &bytes).unwrap();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&big)
            .unwrap()
            .set_len(header.len() as u64 + 4 * n as u64)
            .unwrap();
        let e = npy::read::<f32>(&big).unwrap_err().to_string();
        assert!(e.contains("big.npy") && e.contains("over the limit of 2147483648 bytes"), "{e}");
    }

    #[test]
    fn empty_and_missing_directories() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.json"), "{}").unwrap();
        assert!(matches!(list(dir.path()), Err(CubeError::NoCubes(_))));
        let e = list(&dir.path().join("missing")).unwrap_err();
        assert!(matches!(e, CubeError::ReadDir { .. }) && e.to_string().contains("missing"));
    }
}
