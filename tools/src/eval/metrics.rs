//! The paper's metrics ("Definition of Evaluation Metrics"), exactly:
//!
//! With predicted points P_R, LiDAR points P_L and threshold tau:
//! `TP = #{p in P_R : nn(p, P_L) <= tau}`, `FP = |P_R| - TP`,
//! `FN = #{q in P_L : nn(q, P_R) > tau}`; `D1 = mean_{p in P_R} nn(p, P_L)`,
//! `D2 = sum_{q in P_L} nn(q, P_R) / (TP + FN)`, `CD = (D1 + D2) / 2`;
//! precision `TP / (TP + FP)`, recall `TP / (TP + FN)`, IoU
//! `TP / (TP + FP + FN)`. Per class the same counts on that class's points of
//! both clouds; mIoU is the mean over the classes 1..=4 (ground, tree, pole,
//! wire) that occur in either cloud. Also reported: the conventional recall
//! `#{q in P_L : nn(q, P_R) <= tau} / |P_L|`.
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

/// Geometric counts and scores of one cloud pair at one threshold.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Geometric {
    /// True positives (predictions within tau of the GT).
    pub tp: usize,
    /// False positives.
    pub fp: usize,
    /// False negatives (GT points farther than tau from every prediction).
    pub fn_: usize,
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
    /// Mean of the defined per-class IoUs.
    pub miou: Option<f64>,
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
        cd,
        iou: ratio(tp, tp + fp + fn_),
        precision: ratio(tp, tp + fp),
        recall: ratio(tp, tp + fn_),
        conventional_recall: ratio(covered, gt.len()),
    }
}

/// The paper's table row: geometric metrics over all points plus per-class
/// IoU and mIoU. Labels 0 (free) are ignored in the per-class part.
pub fn evaluate(pred: &[[f32; 3]], pred_label: &[u8], gt: &[[f32; 3]], gt_label: &[u8], tau: f32) -> Metrics {
    let mut per_class_iou = [None; CLASSES];
    for (c, slot) in per_class_iou.iter_mut().enumerate() {
        let label = c as u8 + 1;
        let pick = |pts: &[[f32; 3]], lab: &[u8]| -> Vec<[f32; 3]> {
            pts.iter().zip(lab).filter(|(_, &l)| l == label).map(|(p, _)| *p).collect()
        };
        let (p, g) = (pick(pred, pred_label), pick(gt, gt_label));
        if !p.is_empty() || !g.is_empty() {
            *slot = geometric(&p, &g, tau).iou;
        }
    }
    let defined: Vec<f64> = per_class_iou.iter().flatten().copied().collect();
    let miou = (!defined.is_empty()).then(|| defined.iter().sum::<f64>() / defined.len() as f64);
    Metrics { tau, all: geometric(pred, gt, tau), per_class_iou, miou }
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
