//! Outputs that are never half-written and never collide with user files:
//! the one place for staging logic.
//!
//! * A directory output (`--out DIR`) is written into a hidden sibling
//!   `.DIR.partial-PID-N`, renamed to `DIR` only when the whole command
//!   succeeded and removed otherwise ([`OutDir`], [`Staging`]). A replaced
//!   `DIR` is moved aside to `.DIR.old-PID-N` for the swap and then removed.
//! * A file output is written into a hidden sibling `.NAME.tmp-PID-N`
//!   (created with `create_new`, so it never opens an existing file) and
//!   renamed over `NAME` ([`write_file_atomic`]).
//! * Output-path rules, the same for every command: missing parent
//!   directories are created (and removed again if the command fails before
//!   anything was published); an output that is a symbolic link is refused;
//!   a directory where a file is expected, or a file where a directory is
//!   expected, is refused before any work.
//! * Leftovers of a killed run (`.NAME.partial-PID-N`, `.NAME.tmp-PID-N`,
//!   `.NAME.old-PID-N` once `NAME` exists again) whose process `PID` is no
//!   longer alive are removed by the next run writing the same output; those
//!   of a live process are never touched. (Where liveness cannot be checked,
//!   off Unix, nothing is removed; delete them by hand.)

use anyhow::{anyhow, bail, Context, Result};
use std::path::{Path, PathBuf};

/// Tag of staging directories: `.NAME.partial-PID-N`.
pub const STAGING_TAG: &str = "partial";
/// Tag of a replaced output moved aside: `.NAME.old-PID-N`.
pub const OLD_TAG: &str = "old";
/// Tag of staged files: `.NAME.tmp-PID-N`.
pub const TMP_TAG: &str = "tmp";

/// The checked `--out` target directory.
#[derive(Debug)]
pub struct OutDir {
    /// The target directory.
    pub path: PathBuf,
    parent: PathBuf,
    name: String,
    /// It exists (as an empty directory, or replaceable with --force).
    exists: bool,
    /// Commit moves the staged entries into an existing directory instead
    /// of replacing it ([`OutDir::check_merge`]).
    merge: bool,
    /// Ancestors of `path` that do not exist yet, outermost first.
    missing: Vec<PathBuf>,
}

/// `out`'s parent directory (`.` for a bare name) and file name.
fn split(flag: &str, out: &Path) -> Result<(PathBuf, String)> {
    let name = out
        .file_name()
        .filter(|n| *n != "." && *n != "..")
        .ok_or_else(|| anyhow!("{flag} {}: must end in a file or directory name", out.display()))?
        .to_string_lossy()
        .into_owned();
    let parent = match out.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    Ok((parent, name))
}

/// The ancestors of `dir` (itself included) that do not exist, outermost
/// first; the nearest existing one must be a directory.
fn missing_ancestors(flag: &str, out: &Path, dir: &Path) -> Result<Vec<PathBuf>> {
    let mut missing = Vec::new();
    let mut p = dir.to_path_buf();
    loop {
        match std::fs::symlink_metadata(&p) {
            // Not a directory: a file further up, reported when reached.
            Err(e) if matches!(e.kind(), std::io::ErrorKind::NotFound | std::io::ErrorKind::NotADirectory) => {
                missing.push(p.clone());
                match p.parent() {
                    Some(q) if !q.as_os_str().is_empty() => p = q.to_path_buf(),
                    _ => break,
                }
            }
            Err(e) => return Err(e).with_context(|| format!("{flag} {}: {}", out.display(), p.display())),
            Ok(_) if p.is_dir() => break,
            Ok(_) => bail!("{flag} {}: {} exists and is not a directory", out.display(), p.display()),
        }
    }
    missing.reverse();
    Ok(missing)
}

/// Creates `missing` (outermost first); returns those it created.
fn create_missing(missing: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut created = Vec::new();
    for d in missing {
        match std::fs::create_dir(d) {
            Ok(()) => created.push(d.clone()),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && d.is_dir() => {}
            Err(e) => {
                remove_created(&created);
                return Err(e).with_context(|| format!("creating the directory {}", d.display()));
            }
        }
    }
    Ok(created)
}

/// Removes the directories `created` by [`create_missing`], innermost first,
/// as long as they are empty.
fn remove_created(created: &[PathBuf]) {
    for d in created.iter().rev() {
        if std::fs::remove_dir(d).is_err() {
            break;
        }
    }
}

impl OutDir {
    /// Checks `--out`: it does not exist, is empty, or (with `force`) may be
    /// replaced, unless it holds one of `inputs`; it is not a symbolic link
    /// or a file; its missing parents can be created.
    pub fn check(out: &Path, force: bool, inputs: &[&Path]) -> Result<OutDir> {
        Self::check_with(out, force, false, inputs)
    }

    /// Like [`OutDir::check`], but an existing non-empty directory is kept:
    /// [`Staging::commit`] moves the staged entries into it (replacing
    /// entries of the same name, keeping the others).
    pub fn check_merge(out: &Path, inputs: &[&Path]) -> Result<OutDir> {
        Self::check_with(out, true, true, inputs)
    }

    fn check_with(out: &Path, force: bool, merge: bool, inputs: &[&Path]) -> Result<OutDir> {
        let (parent, name) = split("--out", out)?;
        let missing = missing_ancestors("--out", out, &parent)?;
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
                if !empty && !merge {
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
        Ok(OutDir { path: out.to_path_buf(), parent, name, exists, merge, missing })
    }

    /// A new sibling path `.NAME.TAG-PID-N` that does not exist yet.
    fn sibling(&self, tag: &str, create: bool) -> Result<PathBuf> {
        for n in 0..1000 {
            let p = self.parent.join(hidden_name(&self.name, tag, n));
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

/// `.NAME.TAG-PID-N` of this process.
fn hidden_name(name: &str, tag: &str, n: usize) -> String {
    format!(".{name}.{tag}-{}-{n}", std::process::id())
}

/// The PID of a hidden `.NAME.TAG-PID-N` entry (or `.NAME.partial-PID`,
/// the one name older versions used, for the `partial` tag only); `None`
/// for any other name, so a user's `.NAME.old-2019` is never taken for a
/// leftover.
fn hidden_pid(entry: &str, name: &str, tag: &str) -> Option<u32> {
    let rest = entry.strip_prefix('.')?.strip_prefix(name)?.strip_prefix('.')?.strip_prefix(tag)?.strip_prefix('-')?;
    let (pid, n) = match rest.split_once('-') {
        Some((pid, n)) => (pid, Some(n)),
        None if tag == STAGING_TAG => (rest, None),
        None => return None,
    };
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(pid) || n.is_some_and(|n| !digits(n)) {
        return None;
    }
    pid.parse().ok()
}

/// Whether process `pid` may be alive (true whenever it cannot be ruled out).
#[cfg(unix)]
pub fn process_alive(pid: u32) -> bool {
    extern "C" {
        fn kill(pid: i32, sig: i32) -> i32;
    }
    /// `ESRCH` ("no such process") on Linux and macOS.
    const ESRCH: i32 = 3;
    let Ok(p) = i32::try_from(pid) else { return true };
    if p <= 0 {
        return true;
    }
    if pid == std::process::id() {
        return true;
    }
    // SAFETY: kill(2) with signal 0 sends no signal; it only checks whether
    // a process with this (positive) id exists. It touches no memory.
    let r = unsafe { kill(p, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(ESRCH)
}

/// Whether this process's effective user owns the entry `m`.
#[cfg(unix)]
fn owned_by_me(m: &std::fs::Metadata) -> bool {
    use std::os::unix::fs::MetadataExt;
    extern "C" {
        fn geteuid() -> u32;
    }
    // SAFETY: geteuid(2) takes no arguments, cannot fail and touches no memory.
    m.uid() == unsafe { geteuid() }
}

/// Off Unix nothing is removed automatically (see [`process_alive`]).
#[cfg(not(unix))]
fn owned_by_me(_m: &std::fs::Metadata) -> bool {
    false
}

/// Whether process `pid` may be alive: off Unix this cannot be checked, so
/// always true (leftovers are never removed automatically).
#[cfg(not(unix))]
pub fn process_alive(_pid: u32) -> bool {
    true
}

/// Removes the leftovers of killed runs next to `parent/name` (see the
/// module documentation): hidden entries tagged `tags` whose process is
/// dead. Failures only warn: they never stop the command.
fn remove_stale(parent: &Path, name: &str, tags: &[&str]) {
    let Ok(entries) = std::fs::read_dir(parent) else { return };
    for e in entries.flatten() {
        let entry = e.file_name().to_string_lossy().into_owned();
        for &tag in tags {
            let Some(pid) = hidden_pid(&entry, name, tag) else { continue };
            if process_alive(pid) {
                continue;
            }
            // A moved-aside output is only garbage once the new one is in place.
            if tag == OLD_TAG && std::fs::symlink_metadata(parent.join(name)).is_err() {
                eprintln!(
                    "warning: {} holds the previous {name} of a run that was killed; rename it back or remove it",
                    parent.join(&entry).display()
                );
                continue;
            }
            let path = parent.join(&entry);
            let r = match std::fs::symlink_metadata(&path) {
                // Only entries of this user: another account's run (or
                // file) is never removed, whatever its PID says.
                Ok(m) if !owned_by_me(&m) => continue,
                Ok(m) if m.is_dir() => std::fs::remove_dir_all(&path),
                Ok(_) => std::fs::remove_file(&path),
                Err(_) => continue,
            };
            match r {
                Ok(()) => eprintln!("removed {}, left by a killed run (process {pid})", path.display()),
                Err(e) => eprintln!("warning: could not remove {} left by a killed run: {e}", path.display()),
            }
        }
    }
}

/// The hidden directory the outputs are written to; removed on drop unless
/// committed (with the parent directories it created).
pub struct Staging {
    /// Where to write.
    pub path: PathBuf,
    committed: bool,
    created: Vec<PathBuf>,
}

impl Staging {
    /// A fresh hidden sibling of `out`; creates `out`'s missing parents and
    /// removes the leftovers of killed runs of the same output.
    pub fn create(out: &OutDir) -> Result<Staging> {
        let created = create_missing(&out.missing)?;
        remove_stale(&out.parent, &out.name, &[STAGING_TAG, OLD_TAG]);
        match out.sibling(STAGING_TAG, true) {
            Ok(path) => Ok(Staging { path, committed: false, created }),
            Err(e) => {
                remove_created(&created);
                Err(e)
            }
        }
    }

    /// Renames the staging directory to `out` (replacing what is there), or
    /// with [`OutDir::check_merge`] moves its entries into an existing `out`.
    pub fn commit(mut self, out: &OutDir) -> Result<()> {
        let target = &out.path;
        if out.merge && target.is_dir() {
            let entries = std::fs::read_dir(&self.path).with_context(|| format!("reading {}", self.path.display()))?;
            for e in entries {
                let e = e.with_context(|| format!("reading {}", self.path.display()))?;
                let to = target.join(e.file_name());
                std::fs::rename(e.path(), &to)
                    .with_context(|| format!("renaming {} to {}", e.path().display(), to.display()))?;
            }
            self.committed = true;
            std::fs::remove_dir(&self.path).with_context(|| format!("removing {}", self.path.display()))?;
            return Ok(());
        }
        let mut old = None;
        if out.exists && std::fs::symlink_metadata(target).is_ok() {
            let empty = std::fs::read_dir(target).map(|mut d| d.next().is_none()).unwrap_or(false);
            if empty {
                std::fs::remove_dir(target).with_context(|| format!("replacing the empty {}", target.display()))?;
            } else {
                let aside = out.sibling(OLD_TAG, false)?;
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
            remove_created(&self.created);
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

/// Checks a file output `path` before any work: not a directory, not a
/// symbolic link, its nearest existing ancestor a directory (missing parents
/// are created when it is written).
pub fn check_file_out(path: &Path) -> Result<()> {
    let (parent, _) = split("output", path)?;
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => {
            bail!("{}: is a symbolic link; give the file it points to", path.display())
        }
        Ok(m) if m.is_dir() => bail!("{}: is a directory, expected a file path", path.display()),
        _ => {}
    }
    missing_ancestors("output", path, &parent)?;
    Ok(())
}

/// Writes `bytes` to the file `path` atomically: into a new hidden sibling
/// `.NAME.tmp-PID-N` (never an existing file: opened with `create_new`),
/// then renamed over `path`. A directory or a symbolic link at `path` is
/// refused before anything is written; missing parent directories are
/// created; a failed write or rename removes the temporary file (and the
/// parents it created), so nothing is left behind.
pub fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    check_file_out(path)?;
    let (parent, name) = split("output", path)?;
    let created = create_missing(&missing_ancestors("output", path, &parent)?)?;
    remove_stale(&parent, &name, &[TMP_TAG]);
    let mut tmp = None;
    for n in 0..1000 {
        let p = parent.join(hidden_name(&name, TMP_TAG, n));
        match std::fs::OpenOptions::new().write(true).create_new(true).open(&p) {
            Ok(f) => {
                tmp = Some((p, f));
                break;
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => {
                remove_created(&created);
                return Err(e).with_context(|| format!("creating a temporary file in {}", parent.display()));
            }
        }
    }
    let Some((tmp, mut file)) = tmp else {
        remove_created(&created);
        bail!("cannot find a free temporary file name for {} in {}", name, parent.display());
    };
    // A file replaced keeps its permissions (a 0600 output stays 0600);
    // the data reaches the disk before the rename publishes it, so a crash
    // leaves the old file or the whole new one, never an empty one.
    let keep_mode = std::fs::symlink_metadata(path).ok().filter(|m| m.is_file()).map(|m| m.permissions());
    let written = file
        .write_all(bytes)
        .and_then(|()| file.flush())
        .and_then(|()| keep_mode.map_or(Ok(()), |mode| file.set_permissions(mode)))
        .and_then(|()| file.sync_all());
    drop(file);
    let r = written
        .with_context(|| format!("writing {}", tmp.display()))
        .and_then(|()| std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display())));
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
        remove_created(&created);
    }
    r
}

#[cfg(all(test, unix))]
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

    /// Every entry of `dir` as its name, sorted.
    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    }

    #[test]
    fn a_file_is_staged_under_a_hidden_unique_name_never_a_users_file() {
        let tmp = tempfile::tempdir().unwrap();
        // The names the old code staged to (`PATH.with_extension("partial")`).
        std::fs::write(tmp.path().join("model.partial"), b"user weights").unwrap();
        std::fs::write(tmp.path().join("notes.partial"), b"user notes").unwrap();
        write_file_atomic(&tmp.path().join("model.srb"), b"blob").unwrap();
        write_file_atomic(&tmp.path().join("notes.safetensors"), b"model").unwrap();
        assert_eq!(std::fs::read(tmp.path().join("model.partial")).unwrap(), b"user weights");
        assert_eq!(std::fs::read(tmp.path().join("notes.partial")).unwrap(), b"user notes");
        assert_eq!(names(tmp.path()), ["model.partial", "model.srb", "notes.partial", "notes.safetensors"]);
        // A symbolic link is refused like an --out directory link.
        let link = tmp.path().join("link.srb");
        std::os::unix::fs::symlink(tmp.path().join("model.srb"), &link).unwrap();
        let e = write_file_atomic(&link, b"x").unwrap_err().to_string();
        assert!(e.contains("is a symbolic link"), "{e}");
        assert_eq!(std::fs::read(tmp.path().join("model.srb")).unwrap(), b"blob");
    }

    #[test]
    fn missing_parents_are_created_and_removed_again_on_failure() {
        let tmp = tempfile::tempdir().unwrap();
        write_file_atomic(&tmp.path().join("a/b/c.bin"), b"c").unwrap();
        assert_eq!(std::fs::read(tmp.path().join("a/b/c.bin")).unwrap(), b"c");
        let out = OutDir::check(&tmp.path().join("x/y/run01"), false, &[]).unwrap();
        assert!(!tmp.path().join("x").exists(), "checking creates nothing");
        let staging = Staging::create(&out).unwrap();
        assert!(staging.path.starts_with(tmp.path().join("x/y")));
        drop(staging);
        assert!(!tmp.path().join("x").exists(), "a failed run removes the parents it created");
        let staging = Staging::create(&out).unwrap();
        std::fs::write(staging.path.join("f"), b"f").unwrap();
        staging.commit(&out).unwrap();
        assert_eq!(std::fs::read(tmp.path().join("x/y/run01/f")).unwrap(), b"f");
        assert_eq!(names(&tmp.path().join("x/y")), ["run01"]);
        // A file on the way is refused before anything is created.
        std::fs::write(tmp.path().join("file"), b"").unwrap();
        let e = OutDir::check(&tmp.path().join("file/sub/out"), false, &[]).unwrap_err().to_string();
        assert!(e.contains("exists and is not a directory"), "{e}");
        let e = write_file_atomic(&tmp.path().join("file/out.bin"), b"").unwrap_err().to_string();
        assert!(e.contains("exists and is not a directory"), "{e}");
    }

    #[test]
    fn leftovers_of_dead_processes_are_removed_and_those_of_live_ones_kept() {
        let tmp = tempfile::tempdir().unwrap();
        // i32::MAX is above every pid_max (Linux 2^22, macOS 99999): dead.
        let dead = 2147483647u32;
        assert!(!process_alive(dead));
        let live = std::os::unix::process::parent_id();
        assert!(process_alive(live) && process_alive(std::process::id()));
        for n in [
            format!(".seq.partial-{dead}-0"),
            format!(".seq.partial-{dead}"),
            format!(".seq.partial-{live}-0"),
            format!(".seq.old-{dead}-3"),
            format!(".seq2.partial-{dead}-0"),
            format!(".seq.partial-x{dead}-0"),
            // A user's backups that only look like the other tags' names
            // without their `-N`: never leftovers.
            ".seq.old-2019".to_string(),
            ".seq.tmp-42".to_string(),
        ] {
            std::fs::create_dir(tmp.path().join(n)).unwrap();
        }
        std::fs::write(tmp.path().join(format!(".f.bin.tmp-{dead}-0")), b"").unwrap();
        std::fs::write(tmp.path().join(format!(".f.bin.tmp-{live}-0")), b"").unwrap();
        // `seq` does not exist: the moved-aside previous output is kept.
        let out = OutDir::check(&tmp.path().join("seq"), false, &[]).unwrap();
        let staging = Staging::create(&out).unwrap();
        let mine = staging.path.file_name().unwrap().to_string_lossy().into_owned();
        let mut want = vec![
            format!(".f.bin.tmp-{dead}-0"),
            format!(".f.bin.tmp-{live}-0"),
            format!(".seq.old-{dead}-3"),
            format!(".seq.partial-{live}-0"),
            format!(".seq.partial-x{dead}-0"),
            format!(".seq2.partial-{dead}-0"),
            ".seq.old-2019".to_string(),
            ".seq.tmp-42".to_string(),
            mine,
        ];
        want.sort();
        assert_eq!(names(tmp.path()), want);
        staging.commit(&out).unwrap();
        // Now `seq` exists: the next run also removes the dead `old` one.
        let out = OutDir::check(&tmp.path().join("seq"), false, &[]).unwrap();
        Staging::create(&out).unwrap().commit(&out).unwrap();
        write_file_atomic(&tmp.path().join("f.bin"), b"f").unwrap();
        let mut want = vec![
            format!(".f.bin.tmp-{live}-0"),
            format!(".seq.partial-{live}-0"),
            format!(".seq.partial-x{dead}-0"),
            format!(".seq2.partial-{dead}-0"),
            ".seq.old-2019".to_string(),
            ".seq.tmp-42".to_string(),
            "f.bin".to_string(),
            "seq".to_string(),
        ];
        want.sort();
        assert_eq!(names(tmp.path()), want);
    }

    #[test]
    fn a_replaced_file_keeps_its_permissions() {
        use std::os::unix::fs::PermissionsExt;
        let tmp = tempfile::tempdir().unwrap();
        let f = tmp.path().join("secret.json");
        std::fs::write(&f, b"old").unwrap();
        std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).unwrap();
        write_file_atomic(&f, b"new").unwrap();
        assert_eq!(std::fs::read(&f).unwrap(), b"new");
        assert_eq!(std::fs::metadata(&f).unwrap().permissions().mode() & 0o777, 0o600);
    }

    #[test]
    fn a_merge_keeps_other_entries_and_replaces_its_own() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("render");
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join("000001.png"), b"old 1").unwrap();
        std::fs::write(dir.join("000002.png"), b"old 2").unwrap();
        let out = OutDir::check_merge(&dir, &[]).unwrap();
        let staging = Staging::create(&out).unwrap();
        std::fs::write(staging.path.join("000002.png"), b"new 2").unwrap();
        std::fs::write(staging.path.join("000003.png"), b"new 3").unwrap();
        staging.commit(&out).unwrap();
        assert_eq!(names(tmp.path()), ["render"]);
        assert_eq!(names(&dir), ["000001.png", "000002.png", "000003.png"]);
        assert_eq!(std::fs::read(dir.join("000002.png")).unwrap(), b"new 2");
        assert_eq!(std::fs::read(dir.join("000001.png")).unwrap(), b"old 1");
    }
}
