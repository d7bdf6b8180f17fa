//! Checkpoint access: the [`WeightSource`] trait (implemented by the tools
//! and quant crates over safetensors files or blobs in memory), the full
//! up-front check ([`check_weights`], [`WeightReport`]) and the loader sink.
//!
//! Names are Pointcept state_dict keys behind a caller prefix (`backbone.`,
//! `module.backbone.`, or empty). Every expected tensor is checked before
//! anything is read: missing, mis-shaped and (under the prefix) unexpected
//! tensors are all reported, with names and shapes. `num_batches_tracked`
//! of a BatchNorm is accepted and ignored. Conv weights may be stored in
//! spconv 2 (`[out, k, k, k, in]`) or spconv 1 (`[k, k, k, in, out]`)
//! layout; a shape that fits both needs [`LoadOptions::conv_layout`].
//!
//! One file a concept: `source.rs` (the trait, [`Dims`], names),
//! `check.rs` (the check and its issues), `report.rs` ([`WeightReport`]),
//! `load.rs` (the loader sink), `expected.rs` (what a configuration holds).

mod check;
mod expected;
mod load;
mod report;
mod source;

pub use check::{check_weights, IssueCounts, IssueKind, WeightIssue};
pub use expected::{tensor_counts, visit_expected, TensorCounts};
pub(crate) use load::LoadSink;
pub use report::{ReportEntry, WeightReport, REPORT_CAPACITY};
pub use source::{Dims, LoadOptions, WeightSource, FOLDED_BN, MAX_FULL_NAME, MAX_PREFIX, MAX_RANK};
