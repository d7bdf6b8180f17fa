//! Helpers shared by the command-line tests (`mod common;` in each file).
#![allow(dead_code)] // each test binary uses its own subset

use std::path::Path;
use std::process::{Command, Output};

/// Runs the `semradiff` binary of this build with `args`.
pub fn semradiff(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_semradiff")).args(args).output().unwrap()
}

/// Asserts success (showing both streams otherwise); returns stdout.
pub fn ok(o: &Output) -> String {
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "failed:\nstdout: {out}\nstderr: {}", String::from_utf8_lossy(&o.stderr));
    out
}

/// Asserts failure; returns stderr.
pub fn err(o: &Output) -> String {
    assert!(!o.status.success(), "unexpectedly succeeded: {}", String::from_utf8_lossy(&o.stdout));
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A path as a command-line argument.
pub fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// The files directly in `dir` as (name, bytes), sorted by name.
pub fn dir_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| (p.file_name().unwrap().to_string_lossy().to_string(), std::fs::read(&p).unwrap()))
        .collect();
    v.sort();
    v
}
