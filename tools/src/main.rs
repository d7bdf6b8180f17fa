//! The `semradiff` command line; see `semradiff --help`.

use clap::{CommandFactory, FromArgMatches};
use semradiff_tools::cmd::{self, Cli};
use std::process::ExitCode;

fn main() -> ExitCode {
    restore_sigpipe();
    // The kernel cap first, so that `--version` names the kernels the
    // command would run.
    if let Err(e) = cmd::limit_kernels_from_env() {
        eprintln!("error: {e:#}");
        return ExitCode::from(cmd::exit_code_of(&e));
    }
    // A usage error exits with cmd::exit_code::USAGE (clap's own 2). The
    // version text is built at run time (the kernel set is probed); leaked
    // once, as clap keeps a `&'static str`.
    let version: &'static str = Box::leak(cmd::version_text().into_boxed_str());
    let matches = Cli::command().version(version).get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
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
