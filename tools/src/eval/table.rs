//! The paper's results table (its Table "Quantitative results ... with
//! different range thresholds"): per method, mIoU and per-class IoU at
//! 0.25 m / 0.5 m, Chamfer distance, IoU, precision and recall at both
//! thresholds, plus the conventional recall. Values are means over frames of
//! the per-frame metrics ([`super::metrics`]); undefined values (a class
//! absent from both clouds of a frame, a zero denominator) are left out of
//! the mean, and a column with no defined value prints as `-`. Each summary
//! also holds the same metrics on the counts pooled over its frames
//! ([`Pooled`]: TP / FP / FN summed, then the ratios) and the label
//! confusion summed over its frames.

use super::metrics::{mean_defined as mean, Confusion, Counts, Metrics, CLASSES, CLASS_NAMES};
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
    /// The metrics of the counts summed over the frames.
    pub pooled: Pooled,
    /// Predicted label vs nearest-GT label, summed over the frames (`None`
    /// for a method without labels).
    pub confusion: Option<Confusion>,
}

/// Metrics of the TP / FP / FN counts summed over all frames of a summary
/// (each frame's points weigh equally, not each frame); ratios in percent.
/// A class's IoU is undefined only when its summed counts are all 0 (the
/// absent-class rule of [`super::metrics`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Pooled {
    /// Summed counts over all points.
    pub all: Counts,
    /// Summed counts per class 1..=4.
    pub per_class: [Counts; CLASSES],
    /// IoU (%).
    pub iou: Option<f64>,
    /// Precision (%).
    pub precision: Option<f64>,
    /// Recall, the paper's definition (%).
    pub recall: Option<f64>,
    /// Conventional recall (%): GT points within tau of a prediction / GT points.
    pub conventional_recall: Option<f64>,
    /// IoU per class 1..=4 (%).
    pub per_class_iou: [Option<f64>; CLASSES],
    /// Mean of the defined per-class IoUs (%).
    pub miou: Option<f64>,
}

fn ratio(a: usize, b: usize) -> Option<f64> {
    (b > 0).then(|| 100.0 * a as f64 / b as f64)
}

/// The pooled metrics of `ms` ([`Pooled`]).
pub fn pool(ms: &[Metrics], semantic: bool) -> Pooled {
    let (mut all, mut per_class) = (Counts::default(), [Counts::default(); CLASSES]);
    let (mut covered, mut gt_points) = (0, 0);
    for m in ms {
        all.add(&m.all.counts());
        covered += m.all.covered;
        gt_points += m.all.gt_points;
        for (p, c) in per_class.iter_mut().zip(&m.per_class) {
            p.add(c);
        }
    }
    let per_class_iou = if semantic { per_class.map(|c| c.iou().map(|v| 100.0 * v)) } else { [None; CLASSES] };
    Pooled {
        all,
        per_class,
        iou: all.iou().map(|v| 100.0 * v),
        precision: ratio(all.tp, all.tp + all.fp),
        recall: ratio(all.tp, all.tp + all.fn_),
        conventional_recall: ratio(covered, gt_points),
        per_class_iou,
        miou: if semantic { mean(per_class_iou.iter().copied()) } else { None },
    }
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
        pooled: pool(ms, semantic),
        confusion: semantic.then(|| {
            let mut c = Confusion::default();
            for m in ms {
                c.add(&m.confusion);
            }
            c
        }),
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

/// The report in Markdown: the per-frame means ([`markdown_means`]), the
/// pooled metrics ([`markdown_pooled`]) and the confusion matrices at 0.5 m
/// ([`markdown_confusion`]), each under its own heading.
pub fn markdown(rows: &[Row]) -> String {
    let frames = rows.first().map_or(0, |r| r.at[1].frames);
    let mut s = format!("Means over {frames} scored frame(s) of the per-frame metrics:\n\n");
    s += &markdown_means(rows);
    s += "\nPooled: TP / FP / FN summed over the frames, then the ratios:\n\n";
    s += &markdown_pooled(rows);
    s += &markdown_confusion(rows, 1);
    s
}

/// The pooled metrics in Markdown: per method mIoU and per-class IoU at
/// both thresholds, IoU, precision and recall at both, conventional recall
/// at 0.5 m.
pub fn markdown_pooled(rows: &[Row]) -> String {
    let mut s =
        semantic_header(&["IoU 0.25", "IoU 0.5", "Prec. 0.25", "Prec. 0.5", "Rec. 0.25", "Rec. 0.5", "conv. Rec. 0.5"]);
    for r in rows {
        let [a, b] = [&r.at[0].pooled, &r.at[1].pooled];
        s += &semantic_cells(&r.method, [a.miou, b.miou], [&a.per_class_iou, &b.per_class_iou]);
        s += &format!(
            " {} | {} | {} | {} | {} | {} | {} |\n",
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

/// One confusion matrix per method with labels (threshold `TAUS[t]`):
/// rows the predicted class, columns the label of the nearest LiDAR point
/// within tau ("none": no LiDAR point within tau), points summed over the
/// frames, and each row's share on the diagonal.
pub fn markdown_confusion(rows: &[Row], t: usize) -> String {
    let mut s = String::new();
    for r in rows {
        let Some(c) = &r.at[t].confusion else { continue };
        s += &format!(
            "\nConfusion at {} m, {} (points; rows: predicted, columns: nearest LiDAR label):\n\n",
            TAUS[t], r.method
        );
        s += "| predicted | none within tau | ground | tree | pole | wire | right label |\n|---|---|---|---|---|---|---|\n";
        for (p, counts) in c.counts.iter().enumerate() {
            let total: usize = counts.iter().sum();
            s += &format!("| {} |", CLASS_NAMES[p + 1]);
            for v in counts {
                s += &format!(" {v} |");
            }
            s += &format!(" {} |\n", cell(ratio(counts[p + 1], total), 1));
        }
    }
    s
}

/// The header of a table with one row per method: method, mIoU and
/// per-class IoU at both thresholds, then the `tail` columns.
fn semantic_header(tail: &[&str]) -> String {
    let mut s = String::from("| Method | mIoU 0.25 | mIoU 0.5 |");
    for name in &CLASS_NAMES[1..=CLASSES] {
        s += &format!(" {name} 0.25 | {name} 0.5 |");
    }
    for t in tail {
        s += &format!(" {t} |");
    }
    s += "\n|---|";
    s += &"---|".repeat(2 + 2 * CLASSES + tail.len());
    s.push('\n');
    s
}

/// The first cells of a method's row under [`semantic_header`]: the name,
/// mIoU and per-class IoU at both thresholds.
fn semantic_cells(method: &str, miou: [Option<f64>; 2], per_class: [&[Option<f64>; CLASSES]; 2]) -> String {
    let mut s = format!("| {method} | {} | {} |", cell(miou[0], 2), cell(miou[1], 2));
    for (&a, &b) in per_class[0].iter().zip(per_class[1]) {
        s += &format!(" {} | {} |", cell(a, 2), cell(b, 2));
    }
    s
}

/// The per-frame means in Markdown, laid out like the paper's table (CD is
/// the 0.5 m value).
pub fn markdown_means(rows: &[Row]) -> String {
    let mut s = semantic_header(&[
        "CD (m)",
        "IoU 0.25",
        "IoU 0.5",
        "Prec. 0.25",
        "Prec. 0.5",
        "Rec. 0.25",
        "Rec. 0.5",
        "conv. Rec. 0.5",
    ]);
    for r in rows {
        let [a, b] = &r.at;
        s += &semantic_cells(&r.method, [a.miou, b.miou], [&a.per_class_iou, &b.per_class_iou]);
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
        let md = markdown_means(&[Row { method: "test".into(), at: [s.clone(), s] }]);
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
        assert!(markdown_means(&rows).lines().next().unwrap().chars().count() > COMPACT_WIDTH);
    }

    #[test]
    fn pooled_counts_weigh_points_not_frames() {
        let gt = [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]];
        // Frame 1: 4 of 4 ground points found (IoU 1). Frame 2: one GT point, a
        // tree point, predicted as ground 3 m away (TP 0, FP 1, FN 1).
        let m1 = evaluate(&gt, &[1, 1, 1, 1], &gt, &[1, 1, 1, 1], 0.5);
        let m2 = evaluate(&[[0.0, 3.0, 0.0]], &[1], &[[0.0, 0.0, 0.0]], &[2], 0.5);
        let s = summarize(&[m1, m2], true);
        // Per-frame means: IoU (100 + 0) / 2.
        assert!((s.iou.unwrap() - 50.0).abs() < 1e-9);
        // Pooled: TP 4, FP 1, FN 1 -> 4 / 6.
        assert_eq!(s.pooled.all, Counts { tp: 4, fp: 1, fn_: 1 });
        assert!((s.pooled.iou.unwrap() - 400.0 / 6.0).abs() < 1e-9);
        assert!((s.pooled.precision.unwrap() - 80.0).abs() < 1e-9);
        assert!((s.pooled.conventional_recall.unwrap() - 80.0).abs() < 1e-9);
        // Ground pooled: TP 4, FP 1 (frame 2), FN 0 -> 80 %; tree: FN 1 -> 0 %;
        // pole / wire in neither cloud: undefined, out of the mean.
        assert!((s.pooled.per_class_iou[0].unwrap() - 80.0).abs() < 1e-9);
        assert_eq!(s.pooled.per_class_iou[1], Some(0.0));
        assert_eq!((s.pooled.per_class_iou[2], s.pooled.per_class_iou[3]), (None, None));
        assert!((s.pooled.miou.unwrap() - 40.0).abs() < 1e-9);
        // Per-frame mIoU: frame 1 ground 1.0 -> 1.0; frame 2 ground 0, tree 0 -> 0.
        assert!((s.miou.unwrap() - 50.0).abs() < 1e-9);
        // The confusion is summed: 4 ground on ground, 1 ground with no GT within 0.5 m.
        let c = s.confusion.unwrap();
        assert_eq!((c.counts[0][1], c.counts[0][0]), (4, 1));
        let rows = [Row { method: "m".into(), at: [s.clone(), s] }];
        let md = markdown(&rows);
        for part in [
            "Means over 2 scored frame(s)",
            "Pooled:",
            "Confusion at 0.5 m, m",
            "| ground | 1 | 4 | 0 | 0 | 0 | 80.0 |",
        ] {
            assert!(md.contains(part), "{part}: {md}");
        }
        // Without labels: no confusion, no pooled class columns.
        let g = summarize(&[evaluate(&gt, &[1, 1, 1, 1], &gt, &[1, 1, 1, 1], 0.5)], false);
        assert!(g.confusion.is_none() && g.pooled.miou.is_none() && g.pooled.iou == Some(100.0));
    }
}
