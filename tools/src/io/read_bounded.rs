//! Bounded reads of regular files: the one way the command line reads an
//! input file whole.
//!
//! [`read_file_bounded`] looks at the path's metadata *before* opening it,
//! so a FIFO, socket or device (`/dev/zero`, a named pipe among the cubes)
//! is refused at once instead of blocking the open or streaming forever;
//! checks the file's length against a limit the format or configuration
//! implies; and reads at most `max_bytes + 1` bytes, so a file that grows
//! while it is read is refused too. Every error names the file, what it was
//! read as and the limit. The limits are documented in `docs/limits.md`.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Largest model file (f32 safetensors or blob) and PyTorch state dict read:
/// 2 GiB (the `ours-l` preset holds about 540 MiB of f32 weights).
pub const MAX_MODEL_BYTES: u64 = 2 << 30;
/// Largest `.npy` / raw `.bin` array read (besides the bound its own header
/// or sidecar implies): 2 GiB.
pub const MAX_ARRAY_BYTES: u64 = 2 << 30;
/// Largest small JSON document read: a `--sensor` / `--config` file, a raw
/// cube's sidecar, a PTv3 or model configuration: 1 MiB.
pub const MAX_JSON_BYTES: u64 = 1 << 20;
/// Largest `sequence.json` read: 64 MiB (it lists every frame file).
pub const MAX_SEQUENCE_JSON_BYTES: u64 = 64 << 20;
/// Largest TUM trajectory read without a known frame count: 256 MiB
/// (about a million poses with comments).
pub const MAX_TUM_BYTES: u64 = 256 << 20;
/// Bytes allowed per pose line of a TUM file whose frame count is known
/// (8 numbers in shortest round-trip form take under 200).
pub const MAX_TUM_LINE_BYTES: u64 = 1024;
/// Bytes allowed for a TUM file's header and comments besides its pose lines.
pub const TUM_SLACK_BYTES: u64 = 64 << 10;
/// Largest dataset frame file read (besides the bound the sequence implies): 2 GiB.
pub const MAX_FRAME_BYTES: u64 = 2 << 30;
/// Largest PLY file read: 2 GiB.
pub const MAX_PLY_BYTES: u64 = 2 << 30;
/// A ROS 2 bag (MCAP) read by `run --data BAG.mcap`: read whole, so at most
/// this many bytes (16 GiB).
pub const MAX_BAG_BYTES: u64 = 16 << 30;

/// Why a bounded read failed.
#[derive(Debug, thiserror::Error)]
pub enum ReadErrorKind {
    /// Opening, inspecting or reading failed.
    #[error("{0}")]
    Io(std::io::Error),
    /// A FIFO, socket, device or directory: never read.
    #[error("is {kind}, not a regular file; only regular files are read as {what}")]
    NotRegular {
        /// What the path is (`a FIFO`, `a directory`, ...).
        kind: &'static str,
        /// What it was to be read as.
        what: String,
    },
    /// The file is longer than the limit.
    #[error("is {len} bytes, over the limit of {max} bytes for {what}")]
    TooLarge {
        /// Its length.
        len: u64,
        /// The limit.
        max: u64,
        /// What it was read as.
        what: String,
    },
    /// The file grew past the limit while it was read.
    #[error("grew past the limit of {max} bytes for {what} while it was read")]
    Grew {
        /// The limit.
        max: u64,
        /// What it was read as.
        what: String,
    },
    /// The file's length changed while it was read ([`read_file_bounded_into`]).
    #[error("changed length while it was read as {what}")]
    Changed {
        /// What it was read as.
        what: String,
    },
    /// The file is not UTF-8 text ([`read_to_string_bounded`]).
    #[error("{what} is not UTF-8 text")]
    NotUtf8 {
        /// What it was read as.
        what: String,
    },
}

/// A bounded-read error naming its file.
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", path.display())]
pub struct ReadError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong.
    pub kind: ReadErrorKind,
}

impl ReadError {
    /// The error as an `std::io::Error` whose message does not repeat the
    /// path (for the format modules' error types, which name the file
    /// themselves). An I/O error keeps its kind (`NotFound` stays `NotFound`).
    pub fn into_io(self) -> std::io::Error {
        use std::io::ErrorKind;
        let kind = match &self.kind {
            ReadErrorKind::Io(_) => return self.into_io_inner(),
            ReadErrorKind::NotRegular { .. } => ErrorKind::InvalidInput,
            ReadErrorKind::TooLarge { .. } | ReadErrorKind::Grew { .. } => ErrorKind::FileTooLarge,
            ReadErrorKind::NotUtf8 { .. } | ReadErrorKind::Changed { .. } => ErrorKind::InvalidData,
        };
        std::io::Error::new(kind, self.kind.to_string())
    }

    fn into_io_inner(self) -> std::io::Error {
        match self.kind {
            ReadErrorKind::Io(e) => e,
            other => std::io::Error::other(other.to_string()),
        }
    }
}

/// What a non-regular file is, in words.
fn kind_of(ft: &std::fs::FileType) -> &'static str {
    if ft.is_dir() {
        return "a directory";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "a FIFO (named pipe)";
        }
        if ft.is_socket() {
            return "a socket";
        }
        if ft.is_char_device() {
            return "a character device";
        }
        if ft.is_block_device() {
            return "a block device";
        }
    }
    "not a regular file"
}

/// Opens `path` for reading after checking, on the path and without opening
/// it, that it is a regular file (symlinks are followed), and checks its
/// length against `max_bytes`. Returns the file and its length.
pub fn open_regular(path: &Path, what: &str, max_bytes: u64) -> Result<(File, u64), ReadError> {
    let fail = |kind| ReadError { path: path.to_path_buf(), kind };
    let check = |meta: &std::fs::Metadata| {
        let ft = meta.file_type();
        if !ft.is_file() {
            return Err(fail(ReadErrorKind::NotRegular { kind: kind_of(&ft), what: what.to_string() }));
        }
        if meta.len() > max_bytes {
            return Err(fail(ReadErrorKind::TooLarge { len: meta.len(), max: max_bytes, what: what.to_string() }));
        }
        Ok(meta.len())
    };
    // Before opening: opening a FIFO blocks until a writer appears.
    check(&std::fs::metadata(path).map_err(|e| fail(ReadErrorKind::Io(e)))?)?;
    let file = open_nonblocking(path).map_err(|e| fail(ReadErrorKind::Io(e)))?;
    // The path may have been replaced in between: check what was opened
    // (a FIFO swapped in is opened without blocking, then refused here).
    let len = check(&file.metadata().map_err(|e| fail(ReadErrorKind::Io(e)))?)?;
    Ok((file, len))
}

/// Opens `path` read-only. On Linux with `O_NONBLOCK`, so that even a path
/// replaced by a FIFO after the check cannot block the open; the flag does
/// nothing to the reads of a regular file.
fn open_nonblocking(path: &Path) -> std::io::Result<File> {
    let mut opts = std::fs::OpenOptions::new();
    opts.read(true);
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::fs::OpenOptionsExt;
        /// `O_NONBLOCK` on Linux (x86_64 and aarch64 alike).
        const O_NONBLOCK: i32 = 0o4000;
        opts.custom_flags(O_NONBLOCK);
    }
    opts.open(path)
}

/// Reads the regular file `path` whole, refusing anything that is not a
/// regular file and anything longer than `max_bytes` (before reading, and
/// again if the file grows while it is read). `what` says what the file is
/// read as, for the error (`"a model file"`, `"an .npy cube"`).
pub fn read_file_bounded(path: &Path, what: &str, max_bytes: u64) -> Result<Vec<u8>, ReadError> {
    let fail = |kind| ReadError { path: path.to_path_buf(), kind };
    let (file, len) = open_regular(path, what, max_bytes)?;
    // `len <= max_bytes`; a file of an implausible length was refused above.
    let mut bytes = Vec::with_capacity(usize::try_from(len).unwrap_or(0));
    file.take(max_bytes.saturating_add(1)).read_to_end(&mut bytes).map_err(|e| fail(ReadErrorKind::Io(e)))?;
    if bytes.len() as u64 > max_bytes {
        return Err(fail(ReadErrorKind::Grew { max: max_bytes, what: what.to_string() }));
    }
    Ok(bytes)
}

/// [`read_file_bounded`] into storage the caller makes from the file's
/// length (at most `max_bytes`): `store(len, head)` gets the length and the
/// first up to 8 bytes (to tell a container by its magic) and returns the
/// buffer (`len` bytes, e.g. a blob's aligned memory), which the whole file
/// is read into with no intermediate copy. A file whose length changes
/// while it is read, or storage of another length, is refused
/// ([`ReadErrorKind::Changed`]).
pub fn read_file_bounded_into<B: AsMut<[u8]>>(
    path: &Path,
    what: &str,
    max_bytes: u64,
    store: impl FnOnce(usize, &[u8]) -> B,
) -> Result<B, ReadError> {
    let fail = |kind| ReadError { path: path.to_path_buf(), kind };
    let changed = || fail(ReadErrorKind::Changed { what: what.to_string() });
    let (mut file, len) = open_regular(path, what, max_bytes)?;
    let len = usize::try_from(len)
        .map_err(|_| fail(ReadErrorKind::TooLarge { len, max: usize::MAX as u64, what: what.to_string() }))?;
    let mut head = [0u8; 8];
    let h = len.min(head.len());
    let io = |e: std::io::Error| {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            changed()
        } else {
            fail(ReadErrorKind::Io(e))
        }
    };
    file.read_exact(&mut head[..h]).map_err(io)?;
    let mut buf = store(len, &head[..h]);
    let bytes = buf.as_mut();
    if bytes.len() != len {
        return Err(changed());
    }
    bytes[..h].copy_from_slice(&head[..h]);
    file.read_exact(&mut bytes[h..]).map_err(io)?;
    if file.read(&mut head[..1]).map_err(|e| fail(ReadErrorKind::Io(e)))? != 0 {
        return Err(changed());
    }
    Ok(buf)
}

/// [`read_file_bounded`] for UTF-8 text.
pub fn read_to_string_bounded(path: &Path, what: &str, max_bytes: u64) -> Result<String, ReadError> {
    let bytes = read_file_bounded(path, what, max_bytes)?;
    String::from_utf8(bytes)
        .map_err(|_| ReadError { path: path.to_path_buf(), kind: ReadErrorKind::NotUtf8 { what: what.to_string() } })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    /// Runs `f` on a thread and fails the test if it takes longer than 10 s
    /// (a FIFO opened for reading blocks until a writer appears).
    fn within_seconds<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(f());
        });
        rx.recv_timeout(Duration::from_secs(10)).expect("the read blocked (more than 10 s)")
    }

    #[test]
    fn reads_into_the_callers_storage_with_the_head_first() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.bin");
        std::fs::write(&path, b"SEMRADIFbody bytes").unwrap();
        let mut seen = (0, Vec::new());
        let got = read_file_bounded_into(&path, "a test file", 100, |len, head| {
            seen = (len, head.to_vec());
            vec![0xaau8; len]
        })
        .unwrap();
        assert_eq!(got, b"SEMRADIFbody bytes");
        assert_eq!(seen, (18, b"SEMRADIF".to_vec()));
        // A file shorter than the head.
        std::fs::write(&path, b"abc").unwrap();
        let got = read_file_bounded_into(&path, "a test file", 100, |len, head| {
            assert_eq!((len, head), (3, &b"abc"[..]));
            vec![0u8; len]
        });
        assert_eq!(got.unwrap(), b"abc");
        let e = read_file_bounded_into(&path, "a test file", 2, |len, _| vec![0u8; len]).unwrap_err();
        assert!(matches!(e.kind, ReadErrorKind::TooLarge { len: 3, max: 2, .. }), "{e}");
        // Storage of another length than the file is refused, not overrun.
        let e = read_file_bounded_into(&path, "a test file", 100, |_, _| vec![0u8; 2]).unwrap_err();
        assert!(matches!(e.kind, ReadErrorKind::Changed { .. }), "{e}");
    }

    #[test]
    fn reads_regular_files_within_the_limit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.bin");
        std::fs::write(&path, b"hello").unwrap();
        assert_eq!(read_file_bounded(&path, "a test file", 5).unwrap(), b"hello");
        assert_eq!(read_to_string_bounded(&path, "a test file", 100).unwrap(), "hello");
        let e = read_file_bounded(&path, "a test file", 4).unwrap_err();
        assert!(matches!(e.kind, ReadErrorKind::TooLarge { len: 5, max: 4, .. }), "{e}");
        let text = e.to_string();
        assert!(text.contains("a.bin") && text.contains("limit of 4 bytes for a test file"), "{text}");
        std::fs::write(&path, b"\xff\xfe").unwrap();
        assert!(matches!(read_to_string_bounded(&path, "x", 10).unwrap_err().kind, ReadErrorKind::NotUtf8 { .. }));
        let e = read_file_bounded(&dir.path().join("missing"), "x", 10).unwrap_err();
        assert!(e.to_string().contains("missing"), "{e}");
        assert_eq!(e.into_io().kind(), std::io::ErrorKind::NotFound);
    }

    #[test]
    fn a_huge_sparse_file_is_refused_before_reading() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("huge.safetensors");
        let f = File::create(&path).unwrap();
        // Sparse: no disk space, and nothing is read.
        f.set_len(MAX_MODEL_BYTES + 1).unwrap();
        let e = read_file_bounded(&path, "a model file", MAX_MODEL_BYTES).unwrap_err();
        assert!(matches!(e.kind, ReadErrorKind::TooLarge { .. }), "{e}");
        assert!(e.to_string().contains("huge.safetensors"), "{e}");
        let io = e.into_io();
        assert_eq!(io.kind(), std::io::ErrorKind::FileTooLarge);
        assert!(io.to_string().contains("over the limit of 2147483648 bytes"), "{io}");
    }

    #[test]
    fn directories_and_devices_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let e = read_file_bounded(dir.path(), "a cube", 10).unwrap_err();
        assert!(matches!(e.kind, ReadErrorKind::NotRegular { kind: "a directory", .. }), "{e}");
        #[cfg(unix)]
        {
            // An endless stream.
            let e = within_seconds(|| read_file_bounded(Path::new("/dev/zero"), "a model file", 1 << 20).unwrap_err());
            assert!(matches!(e.kind, ReadErrorKind::NotRegular { kind: "a character device", .. }), "{e}");
        }
    }

    #[cfg(unix)]
    #[test]
    fn a_fifo_is_refused_without_blocking() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("000001.npy");
        let st = std::process::Command::new("mkfifo").arg(&fifo).status().expect("mkfifo");
        assert!(st.success());
        let path = fifo.clone();
        let e = within_seconds(move || read_file_bounded(&path, "an .npy cube", 1 << 20).unwrap_err());
        assert!(matches!(e.kind, ReadErrorKind::NotRegular { kind: "a FIFO (named pipe)", .. }), "{e}");
        assert!(e.to_string().contains("000001.npy") && e.to_string().contains("not a regular file"), "{e}");
        let path = fifo.clone();
        assert!(within_seconds(move || open_regular(&path, "x", 10).is_err()));
        // A FIFO swapped in after the path check: the open itself does not
        // block either, and what was opened is then refused.
        #[cfg(target_os = "linux")]
        {
            let path = fifo.clone();
            let ft = within_seconds(move || open_nonblocking(&path).unwrap().metadata().unwrap().file_type());
            assert!(!ft.is_file());
        }
    }
}
