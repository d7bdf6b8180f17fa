//! The paper's results table (its Table "Quantitative results ... with
//! different range thresholds"): per method, mIoU and per-class IoU at
//! 0.25 m / 0.5 m, Chamfer distance, IoU, precision and recall at both
//! thresholds, plus the conventional recall. Values are means over frames of
//! the per-frame metrics ([`super::metrics`]); undefined values (a class
//! absent from both clouds of a frame, a zero denominator) are left out of
//! the mean, and a column with no defined value prints as `-`.

use super::metrics::{Metrics, CLASSES, CLASS_NAMES};
use serde::Serialize;

/// Thresholds of the table, metres.
pub const TAUS: [f32; 2] = [0.25, 0.5];

/// One method's means at one threshold (ratios in percent, CD in metres).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Summary {
    /// Threshold, metres.
    pub tau: f32,
    /// Frames averaged.
    pub frames: usize,
    /// Chamfer distance (m).
    pub cd: Option<f64>,
    /// IoU (%).
    pub iou: Option<f64>,
    /// Precision (%).
    pub precision: Option<f64>,
    /// Recall, the paper's definition (%).
    pub recall: Option<f64>,
    /// Conventional recall (%).
    pub conventional_recall: Option<f64>,
    /// IoU per class 1..=4 (%).
    pub per_class_iou: [Option<f64>; CLASSES],
    /// mIoU (%).
    pub miou: Option<f64>,
}

fn mean(v: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v.flatten() {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

/// Means over frames of `ms` (all at the same threshold). `semantic`: the
/// method predicts labels (CFAR does not: its class columns stay empty).
pub fn summarize(ms: &[Metrics], semantic: bool) -> Summary {
    let pct = |x: Option<f64>| x.map(|v| 100.0 * v);
    let mut per_class = [None; CLASSES];
    if semantic {
        for (c, slot) in per_class.iter_mut().enumerate() {
            *slot = pct(mean(ms.iter().map(|m| m.per_class_iou[c])));
        }
    }
    Summary {
        tau: ms.first().map_or(0.0, |m| m.tau),
        frames: ms.len(),
        cd: mean(ms.iter().map(|m| m.all.cd)),
        iou: pct(mean(ms.iter().map(|m| m.all.iou))),
        precision: pct(mean(ms.iter().map(|m| m.all.precision))),
        recall: pct(mean(ms.iter().map(|m| m.all.recall))),
        conventional_recall: pct(mean(ms.iter().map(|m| m.all.conventional_recall))),
        per_class_iou: per_class,
        miou: if semantic { pct(mean(ms.iter().map(|m| m.miou))) } else { None },
    }
}

/// A method's row: its name and its summaries at [`TAUS`].
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// Method name.
    pub method: String,
    /// Means at 0.25 m and 0.5 m.
    pub at: [Summary; 2],
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".to_string(), |x| format!("{x:.digits$}"))
}

/// The table in Markdown, laid out like the paper's (CD is the 0.5 m value).
pub fn markdown(rows: &[Row]) -> String {
    let mut s = String::from("| Method | mIoU 0.25 | mIoU 0.5 |");
    for name in &CLASS_NAMES[1..=CLASSES] {
        s += &format!(" {name} 0.25 | {name} 0.5 |");
    }
    s += " CD (m) | IoU 0.25 | IoU 0.5 | Prec. 0.25 | Prec. 0.5 | Rec. 0.25 | Rec. 0.5 | conv. Rec. 0.5 |\n|---|";
    s += &"---|".repeat(2 + 2 * CLASSES + 1 + 6 + 1);
    s.push('\n');
    for r in rows {
        let [a, b] = &r.at;
        s += &format!("| {} | {} | {} |", r.method, cell(a.miou, 2), cell(b.miou, 2));
        for c in 0..CLASSES {
            s += &format!(" {} | {} |", cell(a.per_class_iou[c], 2), cell(b.per_class_iou[c], 2));
        }
        s += &format!(
            " {} | {} | {} | {} | {} | {} | {} | {} |\n",
            cell(b.cd, 3),
            cell(a.iou, 2),
            cell(b.iou, 2),
            cell(a.precision, 2),
            cell(b.precision, 2),
            cell(a.recall, 2),
            cell(b.recall, 2),
            cell(b.conventional_recall, 2)
        );
    }
    s
}

/// A terminal-width summary at 0.5 m (the full table is [`markdown`]): per
/// method mIoU and per-class IoU, CD, IoU, precision and recall; one line
/// per method, every line at most [`COMPACT_WIDTH`] characters for the
/// table's own method names.
pub fn compact(rows: &[Row]) -> String {
    const FIRST: &str = "method (at 0.5 m, %)";
    let w = rows.iter().map(|r| r.method.chars().count()).max().unwrap_or(0).max(FIRST.len());
    let mut s = format!("{FIRST:<w$} {:>6}", "mIoU");
    for name in &CLASS_NAMES[1..=CLASSES] {
        s += &format!(" {name:>6}");
    }
    s += &format!(" {:>6} {:>6} {:>6} {:>6}\n", "CD (m)", "IoU", "prec.", "recall");
    for r in rows {
        let b = &r.at[1];
        s += &format!("{:<w$} {:>6}", r.method, cell(b.miou, 1));
        for c in 0..CLASSES {
            s += &format!(" {:>6}", cell(b.per_class_iou[c], 1));
        }
        s += &format!(
            " {:>6} {:>6} {:>6} {:>6}\n",
            cell(b.cd, 3),
            cell(b.iou, 1),
            cell(b.precision, 1),
            cell(b.recall, 1)
        );
    }
    s
}

/// Widest line of [`compact`] for method names up to 31 characters (the
/// longest the tables use, `Sem-RaDiff one-step (int8 blob)`).
pub const COMPACT_WIDTH: usize = 100;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::metrics::evaluate;

    #[test]
    fn summaries_average_frames_and_skip_undefined_values() {
        // Frame 1: a perfect prediction of 2 ground points.
        let gt = [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let m1 = evaluate(&gt, &[1, 1], &gt, &[1, 1], 0.5);
        // Frame 2: one of two predictions 3 m off; labels right.
        let pred = [[0.0f32, 0.0, 0.0], [4.0, 0.0, 0.0]];
        let m2 = evaluate(&pred, &[1, 1], &gt, &[1, 1], 0.5);
        let s = summarize(&[m1.clone(), m2.clone()], true);
        assert_eq!(s.frames, 2);
        // Precision 100 % and 50 % -> 75 %.
        assert!((s.precision.unwrap() - 75.0).abs() < 1e-9);
        // Frame 2: TP 1, FP 1, FN 1 (the GT point at x = 1 is 1 m from both predictions) -> IoU 1/3.
        assert!((s.iou.unwrap() - (100.0 + 100.0 / 3.0) / 2.0).abs() < 1e-9);
        // Only ground occurs: tree/pole/wire undefined, mIoU = ground IoU.
        assert_eq!(s.per_class_iou[1], None);
        assert_eq!(s.miou, s.per_class_iou[0]);
        // Without semantics the class columns stay empty.
        let g = summarize(&[m1, m2], false);
        assert_eq!(g.miou, None);
        assert_eq!(g.iou, s.iou);
        let md = markdown(&[Row { method: "test".into(), at: [s.clone(), s] }]);
        assert!(md.starts_with("| Method | mIoU 0.25 |"));
        assert_eq!(md.lines().count(), 3);
        assert_eq!(md.lines().nth(2).unwrap().matches('|').count(), md.lines().next().unwrap().matches('|').count());
    }

    #[test]
    fn the_compact_table_fits_a_terminal_and_holds_the_0_5_m_values() {
        let gt = [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let s = [0.25, 0.5].map(|tau| summarize(&[evaluate(&gt, &[1, 2], &gt, &[1, 2], tau)], true));
        let rows: Vec<Row> = ["CFAR", "Stage I only (coarse voxels)", "Sem-RaDiff one-step (int8 blob)"]
            .iter()
            .map(|m| Row { method: m.to_string(), at: s.clone() })
            .collect();
        let t = compact(&rows);
        assert_eq!(t.lines().count(), 4, "{t}");
        assert!(t.lines().all(|l| l.chars().count() <= COMPACT_WIDTH), "{t}");
        let head: Vec<&str> = t.lines().next().unwrap().split_whitespace().collect();
        for col in ["mIoU", "ground", "tree", "pole", "wire", "CD", "IoU", "prec.", "recall"] {
            assert!(head.contains(&col), "{col}: {t}");
        }
        // Perfect at 0.5 m: 100 % IoU, CD 0.
        let last = t.lines().nth(3).unwrap();
        assert!(
            last.starts_with("Sem-RaDiff one-step (int8 blob)") && last.contains("100.0") && last.contains("0.000"),
            "{t}"
        );
        // The full table has 19 value columns and does not fit.
        assert!(markdown(&rows).lines().next().unwrap().chars().count() > COMPACT_WIDTH);
    }
}
