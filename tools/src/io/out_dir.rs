//! Output directories that are never half-written: outputs go to a hidden
//! staging directory next to `--out`, renamed to `--out` only when the
//! whole command succeeded (and removed otherwise).

use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};

/// The checked `--out` target.
#[derive(Debug)]
pub struct OutDir {
    /// The target directory.
    pub path: PathBuf,
    parent: PathBuf,
    name: String,
    /// It exists (as an empty directory, or replaceable with --force).
    exists: bool,
}

impl OutDir {
    /// Checks `--out`: its parent exists; it does not exist, is empty, or
    /// (with `force`) may be replaced, unless it holds one of `inputs`.
    pub fn check(out: &Path, force: bool, inputs: &[&Path]) -> Result<OutDir> {
        let name = out
            .file_name()
            .ok_or_else(|| anyhow!("--out {}: must name a directory", out.display()))?
            .to_string_lossy()
            .into_owned();
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !parent.is_dir() {
            bail!("--out {}: the parent directory {} does not exist", out.display(), parent.display());
        }
        let exists = match std::fs::symlink_metadata(out) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => false,
            Err(e) => return Err(e).with_context(|| format!("--out {}", out.display())),
            Ok(m) if m.file_type().is_symlink() => {
                bail!("--out {}: is a symbolic link; give the directory it points to", out.display())
            }
            Ok(m) if !m.is_dir() => bail!("--out {}: exists and is not a directory", out.display()),
            Ok(_) => {
                let empty =
                    std::fs::read_dir(out).with_context(|| format!("--out {}", out.display()))?.next().is_none();
                if !empty && !force {
                    bail!("--out {}: exists and is not empty (use --force to replace it)", out.display());
                }
                if !empty {
                    let canonical = out.canonicalize().with_context(|| format!("--out {}", out.display()))?;
                    for input in inputs {
                        if input.canonicalize().is_ok_and(|p| p.starts_with(&canonical)) {
                            bail!(
                                "--out {}: refusing to replace a directory that holds the input {}",
                                out.display(),
                                input.display()
                            );
                        }
                    }
                }
                true
            }
        };
        Ok(OutDir { path: out.to_path_buf(), parent, name, exists })
    }

    /// A new sibling path `.NAME.TAG-PID-N` that does not exist yet.
    fn sibling(&self, tag: &str, create: bool) -> Result<PathBuf> {
        for n in 0..1000 {
            let p = self.parent.join(format!(".{}.{tag}-{}-{n}", self.name, std::process::id()));
            if create {
                match std::fs::create_dir(&p) {
                    Ok(()) => return Ok(p),
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                    Err(e) => return Err(e).with_context(|| format!("creating the staging directory {}", p.display())),
                }
            } else if std::fs::symlink_metadata(&p).is_err() {
                return Ok(p);
            }
        }
        bail!("cannot find a free name for a {tag} directory in {}", self.parent.display())
    }
}

/// The hidden directory the outputs are written to; removed on drop unless
/// committed.
pub struct Staging {
    /// Where to write.
    pub path: PathBuf,
    committed: bool,
}

impl Staging {
    /// A fresh hidden sibling of `out`.
    pub fn create(out: &OutDir) -> Result<Staging> {
        Ok(Staging { path: out.sibling("partial", true)?, committed: false })
    }

    /// Renames the staging directory to `out` (replacing what is there).
    pub fn commit(mut self, out: &OutDir) -> Result<()> {
        let target = &out.path;
        let mut old = None;
        if out.exists {
            let empty = std::fs::read_dir(target).map(|mut d| d.next().is_none()).unwrap_or(false);
            if empty {
                std::fs::remove_dir(target).with_context(|| format!("replacing the empty {}", target.display()))?;
            } else {
                let aside = out.sibling("old", false)?;
                std::fs::rename(target, &aside).with_context(|| format!("moving {} aside", target.display()))?;
                old = Some(aside);
            }
        }
        if let Err(e) = std::fs::rename(&self.path, target) {
            if let Some(aside) = &old {
                let _ = std::fs::rename(aside, target);
            }
            return Err(e).with_context(|| format!("renaming {} to {}", self.path.display(), target.display()));
        }
        self.committed = true;
        if let Some(aside) = old {
            if let Err(e) = std::fs::remove_dir_all(&aside) {
                eprintln!("warning: could not remove the replaced output {}: {e}", aside.display());
            }
        }
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Refuses an output path `out` (given as `flag`) that is one of the input
/// files or lies inside one of the input directories: writing it would
/// overwrite an input. A path that does not exist yet is always fine.
pub fn refuse_inputs(flag: &str, out: &Path, inputs: &[&Path]) -> Result<()> {
    let Ok(o) = out.canonicalize() else { return Ok(()) };
    for input in inputs {
        if let Ok(i) = input.canonicalize() {
            if o == i || (i.is_dir() && o.starts_with(&i)) {
                bail!("{flag} {} would overwrite the input {}", out.display(), input.display());
            }
        }
    }
    Ok(())
}

/// Writes `bytes` to the file `path` atomically: into `PATH.partial` next to
/// it, then renamed over `path`. A directory at `path` is refused before
/// anything is written, and a failed write or rename removes the partial
/// file, so no `.partial` is left behind.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if path.is_dir() {
        bail!("{}: is a directory, expected a file path", path.display());
    }
    let tmp = path.with_extension("partial");
    let r = std::fs::write(&tmp, bytes)
        .with_context(|| format!("writing {}", tmp.display()))
        .and_then(|_| std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display())));
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_symlinked_out_is_named_as_such_and_a_directory_is_not_a_file() {
        let tmp = tempfile::tempdir().unwrap();
        let real = tmp.path().join("real");
        std::fs::create_dir(&real).unwrap();
        let link = tmp.path().join("link");
        std::os::unix::fs::symlink(&real, &link).unwrap();
        let e = OutDir::check(&link, true, &[]).unwrap_err().to_string();
        assert!(e.contains("is a symbolic link"), "{e}");
        let e = write_file_atomic(&real, b"x").unwrap_err().to_string();
        assert!(e.contains("is a directory"), "{e}");
        let file = tmp.path().join("f.bin");
        write_file_atomic(&file, b"abc").unwrap();
        assert_eq!(std::fs::read(&file).unwrap(), b"abc");
        assert!(!tmp.path().join("f.partial").exists());
    }
}
