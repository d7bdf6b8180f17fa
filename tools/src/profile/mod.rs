//! What `semradiff profile` measures with, shared with the benches: FLOP
//! counts per stage ([`flops`]), the machine's GEMM peak as the runtime's
//! kernels reach it ([`peak`]), latency percentiles and the process's
//! resident memory.

pub mod flops;
pub mod peak;

/// The `p`-th percentile (0..=100) of `values` by the nearest-rank rule
/// (the smallest value with at least p % of the values at or below it);
/// NaN for an empty slice.
pub fn percentile(values: &[f64], p: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = (p.clamp(0.0, 100.0) / 100.0 * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

/// The process's peak resident set (VmHWM, Linux), bytes; `None` elsewhere.
pub fn peak_rss() -> Option<usize> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: usize = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Resets the peak resident set to the current one (Linux: `5` into
/// `/proc/self/clear_refs`), so the next [`peak_rss`] is the peak since
/// now. Returns false where the kernel does not allow it.
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), 10.0);
        assert_eq!(percentile(&v, 95.0), 19.0);
        assert_eq!(percentile(&v, 100.0), 20.0);
        assert_eq!(percentile(&v, 0.0), 1.0);
        assert_eq!(percentile(&[3.0, 1.0, 2.0], 50.0), 2.0);
        assert!(percentile(&[], 50.0).is_nan());
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn peak_rss_grows_with_touched_memory() {
        assert!(reset_peak_rss());
        let before = peak_rss().unwrap();
        let big = vec![1u8; 64 << 20];
        let after = peak_rss().unwrap();
        assert!(big.iter().map(|&b| b as usize).sum::<usize>() == 64 << 20);
        assert!(after >= before + (48 << 20), "{before} -> {after}");
    }
}
