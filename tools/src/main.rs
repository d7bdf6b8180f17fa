//! The `semradiff` command line; see `semradiff --help`.

use clap::Parser;
use semradiff_tools::cmd::{self, Cli};
use std::process::ExitCode;

fn main() -> ExitCode {
    restore_sigpipe();
    // A usage error exits with cmd::exit_code::USAGE (clap's own 2).
    let cli = Cli::parse();
    match cmd::run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // `{:#}` prints the whole context chain on one line.
            eprintln!("error: {e:#}");
            ExitCode::from(cmd::exit_code_of(&e))
        }
    }
}

/// Rust ignores SIGPIPE, so `println!` into a closed pipe (`semradiff ... |
/// head`) would panic; restore the default action: the process ends
/// quietly, like any Unix tool. (Declared here: SIGPIPE is 13 and SIG_DFL 0
/// on Linux and macOS; no libc crate needed for one call.)
#[cfg(unix)]
fn restore_sigpipe() {
    extern "C" {
        fn signal(signum: i32, handler: usize) -> usize;
    }
    // SAFETY: signal(2) with a valid signal number and SIG_DFL, called once
    // at start-up before any thread exists; it only changes the disposition.
    unsafe {
        signal(13, 0);
    }
}

#[cfg(not(unix))]
fn restore_sigpipe() {}
