//! The paper's metrics ("Definition of Evaluation Metrics"), exactly:
//!
//! With predicted points P_R, LiDAR points P_L and threshold tau:
//! `TP = #{p in P_R : nn(p, P_L) <= tau}`, `FP = |P_R| - TP`,
//! `FN = #{q in P_L : nn(q, P_R) > tau}`; `D1 = mean_{p in P_R} nn(p, P_L)`,
//! `D2 = sum_{q in P_L} nn(q, P_R) / (TP + FN)`, `CD = (D1 + D2) / 2`;
//! precision `TP / (TP + FP)`, recall `TP / (TP + FN)`, IoU
//! `TP / (TP + FP + FN)`. Per class the same counts on that class's points of
//! both clouds; mIoU is the mean over the classes 1..=4 (ground, tree, pole,
//! wire) whose IoU is defined.
//!
//! **The rule for absent classes** (docs/decisions.md): a class's IoU is
//! undefined only when `TP + FP + FN = 0`, i.e. the class is in neither
//! cloud, and an undefined IoU is left out of the mean; a class only
//! predicted scores 0 (all its points are false positives), a class only in
//! the ground truth scores 0 (all missed). So mIoU is the spec's "mean over
//! the 4 non-free classes" whenever every class is in the ground truth,
//! which the evaluation sequences are chosen to satisfy (models/README.md).
//! The same rule holds for counts pooled over frames ([`Counts::iou`]).
//!
//! Also reported: the conventional recall `#{q in P_L : nn(q, P_R) <= tau} /
//! |P_L|`, and the confusion of labels: for every predicted point, the label
//! of its nearest LiDAR point when that is within tau ([`Confusion`]).
//!
//! Undefined ratios (a zero denominator) are `None`. Distances are Euclidean,
//! metres, computed in f64 from f32 coordinates; nearest neighbours come from
//! a k-d tree (kiddo).

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::Serialize;

/// Number of non-free classes (1 ground, 2 tree, 3 pole, 4 wire).
pub const CLASSES: usize = 4;
/// Class names by label 0..=4.
pub const CLASS_NAMES: [&str; 5] = ["free", "ground", "tree", "pole", "wire"];

/// Point counts of one comparison at one threshold; they add over frames
/// (pooled metrics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// Predictions within tau of a GT point.
    pub tp: usize,
    /// Predictions farther than tau from every GT point.
    pub fp: usize,
    /// GT points farther than tau from every prediction.
    pub fn_: usize,
}

impl Counts {
    /// TP / (TP + FP + FN); `None` when all three are 0 (the class is in
    /// neither cloud).
    pub fn iou(&self) -> Option<f64> {
        ratio(self.tp, self.tp + self.fp + self.fn_)
    }

    /// Adds `o`'s counts (pooling over frames).
    pub fn add(&mut self, o: &Counts) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
    }
}

/// Label confusion at one threshold: `counts[p - 1][g]` is the number of
/// predicted points of class `p` (1..=4) whose nearest LiDAR point has
/// label `g` (1..=4) and lies within tau; `g = 0` counts those with no LiDAR
/// point within tau. Rows sum to the predicted points of that class; the
/// diagonal (`g = p`) are the points whose position and label are both right.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Confusion {
    /// `[predicted class 1..=4][none, ground, tree, pole, wire]`, points.
    pub counts: [[usize; CLASSES + 1]; CLASSES],
}

impl Confusion {
    /// Adds `o`'s counts (pooling over frames).
    pub fn add(&mut self, o: &Confusion) {
        for (r, ro) in self.counts.iter_mut().zip(&o.counts) {
            for (c, co) in r.iter_mut().zip(ro) {
                *c += co;
            }
        }
    }
}

/// Mean of the defined values (`None` when none is).
pub fn mean_defined(v: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v.flatten() {
        s += x;
        n += 1;
    }
    (n > 0).then(|| s / n as f64)
}

/// Geometric counts and scores of one cloud pair at one threshold.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Geometric {
    /// True positives (predictions within tau of the GT).
    pub tp: usize,
    /// False positives.
    pub fp: usize,
    /// False negatives (GT points farther than tau from every prediction).
    pub fn_: usize,
    /// GT points within tau of a prediction (the conventional recall's numerator).
    pub covered: usize,
    /// GT points.
    pub gt_points: usize,
    /// Chamfer distance (D1 + D2) / 2, metres.
    pub cd: Option<f64>,
    /// TP / (TP + FP + FN).
    pub iou: Option<f64>,
    /// TP / (TP + FP).
    pub precision: Option<f64>,
    /// TP / (TP + FN) (the paper's definition).
    pub recall: Option<f64>,
    /// #GT within tau of a prediction / |P_L|.
    pub conventional_recall: Option<f64>,
}

/// The full row of the paper's table at one threshold.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Metrics {
    /// Threshold tau, metres.
    pub tau: f32,
    /// All points regardless of class.
    pub all: Geometric,
    /// Per class 1..=4 (index 0 = ground).
    pub per_class_iou: [Option<f64>; CLASSES],
    /// Per class 1..=4: the counts behind `per_class_iou`.
    pub per_class: [Counts; CLASSES],
    /// Mean of the defined per-class IoUs.
    pub miou: Option<f64>,
    /// Predicted label vs the label of the nearest LiDAR point.
    pub confusion: Confusion,
}

impl Geometric {
    /// The TP / FP / FN counts.
    pub fn counts(&self) -> Counts {
        Counts { tp: self.tp, fp: self.fp, fn_: self.fn_ }
    }
}

fn ratio(a: usize, b: usize) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

/// Nearest-neighbour distances (metres) from every query point to `cloud`;
/// `None` when `cloud` is empty. The k-d tree finds the neighbour; the
/// distance is recomputed in f64 from the coordinates.
pub fn nn_distances(queries: &[[f32; 3]], cloud: &[[f32; 3]]) -> Option<Vec<f64>> {
    if cloud.is_empty() {
        return None;
    }
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(cloud).ok()?;
    Some(
        queries
            .iter()
            .map(|q| {
                let nn = tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
                let p = cloud[nn.item as usize];
                let d2: f64 = (0..3).map(|i| (q[i] as f64 - p[i] as f64).powi(2)).sum();
                d2.sqrt()
            })
            .collect(),
    )
}

/// Geometric metrics of `pred` against `gt` at `tau` metres.
pub fn geometric(pred: &[[f32; 3]], gt: &[[f32; 3]], tau: f32) -> Geometric {
    let tau = tau as f64;
    let to_gt = nn_distances(pred, gt);
    let to_pred = nn_distances(gt, pred);
    let tp = to_gt.as_ref().map_or(0, |d| d.iter().filter(|&&x| x <= tau).count());
    let fp = pred.len() - tp;
    let (fn_, covered) = match &to_pred {
        Some(d) => {
            let far = d.iter().filter(|&&x| x > tau).count();
            (far, gt.len() - far)
        }
        None => (gt.len(), 0),
    };
    let cd = match (&to_gt, &to_pred) {
        (Some(a), Some(b)) if !a.is_empty() && tp + fn_ > 0 => {
            let d1 = a.iter().sum::<f64>() / a.len() as f64;
            let d2 = b.iter().sum::<f64>() / (tp + fn_) as f64;
            Some((d1 + d2) / 2.0)
        }
        _ => None,
    };
    Geometric {
        tp,
        fp,
        fn_,
        covered,
        gt_points: gt.len(),
        cd,
        iou: ratio(tp, tp + fp + fn_),
        precision: ratio(tp, tp + fp),
        recall: ratio(tp, tp + fn_),
        conventional_recall: ratio(covered, gt.len()),
    }
}

/// Label confusion of `pred` against `gt` at `tau` metres ([`Confusion`]);
/// predicted labels outside 1..=4 are not counted, nor are GT labels outside
/// 1..=4 (counted as "none").
pub fn confusion(pred: &[[f32; 3]], pred_label: &[u8], gt: &[[f32; 3]], gt_label: &[u8], tau: f32) -> Confusion {
    let mut out = Confusion::default();
    if gt.is_empty() || pred.is_empty() {
        for &l in pred_label {
            if (1..=CLASSES as u8).contains(&l) {
                out.counts[l as usize - 1][0] += 1;
            }
        }
        return out;
    }
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(gt) else {
        return out;
    };
    for (q, &l) in pred.iter().zip(pred_label) {
        if !(1..=CLASSES as u8).contains(&l) {
            continue;
        }
        let nn = tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
        let (p, g) = (gt[nn.item as usize], gt_label.get(nn.item as usize).copied().unwrap_or(0));
        let d: f64 = (0..3).map(|i| (q[i] as f64 - p[i] as f64).powi(2)).sum::<f64>().sqrt();
        let col = if d <= tau as f64 && (1..=CLASSES as u8).contains(&g) { g as usize } else { 0 };
        out.counts[l as usize - 1][col] += 1;
    }
    out
}

/// The paper's table row: geometric metrics over all points plus per-class
/// IoU, mIoU (the absent-class rule in the module documentation) and the
/// label confusion. Labels 0 (free) are ignored in the per-class part.
pub fn evaluate(pred: &[[f32; 3]], pred_label: &[u8], gt: &[[f32; 3]], gt_label: &[u8], tau: f32) -> Metrics {
    let mut per_class = [Counts::default(); CLASSES];
    for (c, slot) in per_class.iter_mut().enumerate() {
        let label = c as u8 + 1;
        let pick = |pts: &[[f32; 3]], lab: &[u8]| -> Vec<[f32; 3]> {
            pts.iter().zip(lab).filter(|(_, &l)| l == label).map(|(p, _)| *p).collect()
        };
        let (p, g) = (pick(pred, pred_label), pick(gt, gt_label));
        if !p.is_empty() || !g.is_empty() {
            *slot = geometric(&p, &g, tau).counts();
        }
    }
    let per_class_iou = per_class.map(|c| c.iou());
    let miou = mean_defined(per_class_iou.iter().copied());
    Metrics {
        tau,
        all: geometric(pred, gt, tau),
        per_class_iou,
        per_class,
        miou,
        confusion: confusion(pred, pred_label, gt, gt_label, tau),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-9)
    }

    #[test]
    fn hand_made_counts() {
        // GT: three points on the x axis; predictions: one exact, one 0.3 m off, one far.
        let gt = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
        let pred = [[0.0, 0.0, 0.0], [1.0, 0.3, 0.0], [5.0, 0.0, 0.0]];
        let m = geometric(&pred, &gt, 0.25);
        // Within 0.25: only the exact one. GT 1 and 2 have no prediction within 0.25.
        assert_eq!((m.tp, m.fp, m.fn_), (1, 2, 2));
        assert!(close(m.precision, 1.0 / 3.0) && close(m.recall, 1.0 / 3.0) && close(m.iou, 0.2));
        assert!(close(m.conventional_recall, 1.0 / 3.0));
        // D1 = (0 + 0.3 + 3) / 3 = 1.1; D2 = (0 + 0.3 + sqrt(1 + 0.09)) / (TP + FN = 3).
        let d2 = (0.3f32 as f64 + (1.0 + (0.3f32 as f64).powi(2)).sqrt()) / 3.0;
        assert!((m.cd.unwrap() - (((0.3f32 as f64) + 3.0) / 3.0 + d2) / 2.0).abs() < 1e-7);
        let m = geometric(&pred, &gt, 0.5);
        // At 0.5 the 0.3 m one counts for both sides.
        assert_eq!((m.tp, m.fp, m.fn_), (2, 1, 1));
        assert!(close(m.iou, 0.5));
    }

    #[test]
    fn paper_recall_differs_from_conventional_recall() {
        // Two predictions on one GT point: TP = 2, FN = 0 -> paper recall 1, conventional 1/2.
        let gt = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
        let pred = [[0.0, 0.0, 0.1], [0.1, 0.0, 0.0], [10.0, 3.0, 0.0]];
        let m = geometric(&pred, &gt, 0.5);
        assert_eq!((m.tp, m.fp, m.fn_), (2, 1, 1));
        assert!(close(m.recall, 2.0 / 3.0));
        assert!(close(m.conventional_recall, 0.5));
    }

    #[test]
    fn per_class_and_miou() {
        let gt = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let gl = [1, 3];
        // The ground point is found with the right label; the pole is found but labelled wire.
        let pred = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let pl = [1, 4];
        let m = evaluate(&pred, &pl, &gt, &gl, 0.25);
        assert!(close(m.all.iou, 1.0));
        assert_eq!(m.per_class_iou[0], Some(1.0));
        assert_eq!(m.per_class_iou[1], None); // tree absent in both
        assert_eq!(m.per_class_iou[2], Some(0.0)); // pole missed
        assert_eq!(m.per_class_iou[3], Some(0.0)); // wire false alarm
        assert!(close(m.miou, 1.0 / 3.0));
    }

    #[test]
    fn a_class_only_predicted_scores_zero_and_one_in_neither_cloud_is_left_out() {
        let gt = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let gl = [1, 1];
        // Ground found; one extra point labelled tree where the GT has none.
        let pred = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [9.0, 0.0, 0.0]];
        let m = evaluate(&pred, &[1, 1, 2], &gt, &gl, 0.5);
        assert_eq!(m.per_class[1], Counts { tp: 0, fp: 1, fn_: 0 });
        assert_eq!(m.per_class_iou[1], Some(0.0));
        assert_eq!((m.per_class_iou[2], m.per_class_iou[3]), (None, None));
        // Mean over ground (1.0) and tree (0.0) only.
        assert!(close(m.miou, 0.5));
    }

    #[test]
    fn confusion_counts_the_nearest_gt_label_within_tau() {
        let gt = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
        let gl = [1, 3, 4];
        // A ground point right, a wire point on the pole, a pole point 0.4 m from the wire, one far away.
        let pred = [[0.0, 0.0, 0.1], [5.0, 0.0, 0.0], [10.4, 0.0, 0.0], [20.0, 0.0, 0.0]];
        let pl = [1, 4, 3, 2];
        let c = confusion(&pred, &pl, &gt, &gl, 0.5);
        let mut want = [[0usize; CLASSES + 1]; CLASSES];
        want[0][1] = 1; // ground -> ground
        want[3][3] = 1; // wire predicted on a pole
        want[2][4] = 1; // pole predicted on a wire
        want[1][0] = 1; // tree with no GT within 0.5 m
        assert_eq!(c.counts, want);
        // At 0.25 m the pole point (0.4 m off) has no GT within tau.
        let c = confusion(&pred, &pl, &gt, &gl, 0.25);
        assert_eq!((c.counts[2][4], c.counts[2][0]), (0, 1));
        // Row sums are the predicted points per class; labels 0 are not counted.
        let c = confusion(&pred, &[1, 0, 3, 2], &gt, &gl, 0.5);
        assert_eq!(c.counts.iter().flatten().sum::<usize>(), 3);
        // No GT at all: every prediction in the "none" column.
        let c = confusion(&pred, &pl, &[], &[], 0.5);
        assert_eq!(c.counts.iter().map(|r| r[0]).sum::<usize>(), 4);
        let mut sum = Confusion::default();
        sum.add(&c);
        sum.add(&c);
        assert_eq!(sum.counts[0][0], 2);
    }

    #[test]
    fn empty_clouds() {
        let gt = [[0.0, 0.0, 0.0]];
        let m = geometric(&[], &gt, 0.5);
        assert_eq!((m.tp, m.fp, m.fn_), (0, 0, 1));
        assert_eq!((m.precision, m.cd), (None, None));
        assert!(close(m.recall, 0.0) && close(m.iou, 0.0));
        let m = geometric(&gt, &[], 0.5);
        assert_eq!((m.tp, m.fp, m.fn_, m.recall, m.conventional_recall), (0, 1, 0, None, None));
        assert!(evaluate(&[], &[], &[], &[], 0.5).miou.is_none());
    }

    #[test]
    fn kd_tree_matches_brute_force() {
        let mut x = 5u64;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 40) as f32 / (1u64 << 24) as f32 * 20.0
        };
        let a: Vec<[f32; 3]> = (0..500).map(|_| [next(), next(), next()]).collect();
        let b: Vec<[f32; 3]> = (0..300).map(|_| [next(), next(), next()]).collect();
        let d = nn_distances(&a, &b).unwrap();
        for (q, dq) in a.iter().zip(&d) {
            let brute = b
                .iter()
                .map(|p| (0..3).map(|i| (q[i] as f64 - p[i] as f64).powi(2)).sum::<f64>().sqrt())
                .fold(f64::INFINITY, f64::min);
            assert!((brute - dq).abs() < 1e-9);
        }
    }
}
