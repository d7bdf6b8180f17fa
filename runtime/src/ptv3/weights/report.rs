//! A fixed-capacity report of a checkpoint's problems ([`WeightReport`]),
//! printable one line per problem.

use super::check::{check_weights, IssueCounts, IssueKind, WeightIssue};
use super::source::{Dims, LoadOptions, WeightSource, MAX_FULL_NAME};
use crate::error::Result;
use crate::ptv3::config::Ptv3Config;
use core::fmt;
use heapless::{String, Vec};

/// How many issues a [`WeightReport`] keeps with their names.
pub const REPORT_CAPACITY: usize = 32;

/// One kept issue.
#[derive(Clone, Debug)]
pub struct ReportEntry {
    /// What is wrong.
    pub kind: IssueKind,
    /// Full tensor name (truncated to [`MAX_FULL_NAME`] bytes).
    pub name: String<MAX_FULL_NAME>,
    /// Needed shape.
    pub expected: Option<Dims>,
    /// Found shape.
    pub found: Option<Dims>,
}

/// A fixed-capacity list of checkpoint problems (the first
/// [`REPORT_CAPACITY`] with names and shapes, all of them counted); its
/// `Display` prints one line per problem. For unbounded listings use
/// [`check_weights`] with a visitor.
#[derive(Clone, Debug, Default)]
pub struct WeightReport {
    /// Counts of all problems.
    pub counts: IssueCounts,
    /// The first problems.
    pub entries: Vec<ReportEntry, REPORT_CAPACITY>,
}

impl WeightReport {
    /// Checks names and shapes (no values).
    pub fn check(cfg: &Ptv3Config, src: &dyn WeightSource, opts: LoadOptions<'_>) -> Result<Self> {
        Self::check_with(cfg, src, opts, None)
    }

    /// Checks names, shapes and, with `scan`, values (see [`check_weights`]).
    pub fn check_with(
        cfg: &Ptv3Config,
        src: &dyn WeightSource,
        opts: LoadOptions<'_>,
        scan: Option<&mut [f32]>,
    ) -> Result<Self> {
        let mut entries: Vec<ReportEntry, REPORT_CAPACITY> = Vec::new();
        let counts = check_weights(cfg, src, opts, scan, &mut |i: &WeightIssue<'_>| {
            let mut name = String::new();
            for ch in i.name.chars() {
                if name.push(ch).is_err() {
                    break;
                }
            }
            let _ = entries.push(ReportEntry { kind: i.kind, name, expected: i.expected, found: i.found });
        })?;
        Ok(WeightReport { counts, entries })
    }

    /// No problem.
    pub fn is_clean(&self) -> bool {
        self.counts.is_clean()
    }

    /// Problems counted but not listed.
    pub fn unlisted(&self) -> usize {
        self.counts.total() - self.entries.len()
    }
}

impl fmt::Display for WeightReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.counts;
        writeln!(
            f,
            "{} weight problem(s): {} missing, {} unexpected, {} mis-shaped, {} ambiguous conv layout, {} non-finite",
            c.total(),
            c.missing,
            c.extra,
            c.misshaped,
            c.ambiguous,
            c.non_finite
        )?;
        for e in &self.entries {
            let what = match e.kind {
                IssueKind::Missing => "missing",
                IssueKind::Extra => "unexpected",
                IssueKind::Misshaped => "mis-shaped",
                IssueKind::AmbiguousLayout => "ambiguous layout (set the conv layout)",
                IssueKind::NonFinite => "non-finite values",
            };
            write!(f, "  {what}: {}", e.name)?;
            if let Some(d) = e.found {
                write!(f, " {d}")?;
            }
            if let Some(d) = e.expected {
                write!(f, " (expected {d})")?;
            }
            writeln!(f)?;
        }
        if self.unlisted() > 0 {
            writeln!(f, "  ... and {} more", self.unlisted())?;
        }
        Ok(())
    }
}
