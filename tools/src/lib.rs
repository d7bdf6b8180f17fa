//! Library side of the `semradiff` command line: file formats and commands.
//!
//! The runtime (`semradiff-runtime`) is `no_std` and knows nothing of files;
//! every file format lives here, in [`io`] (one small module per format), and
//! the subcommands of the `semradiff` binary live in [`cmd`].

pub mod cmd;
pub mod dataset;
pub mod eval;
pub mod infer;
pub mod io;
pub mod model_io;
pub mod profile;
pub mod ptv3_io;
pub mod render;
pub mod sim;
