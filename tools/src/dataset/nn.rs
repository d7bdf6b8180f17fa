//! Exact fixed-radius neighbour queries on 3-D points with a uniform hash
//! grid (cell = radius), for the precision / recall counts of the paper's
//! metrics table.

use std::collections::HashMap;

/// Points bucketed in cubic cells of edge `radius`.
#[derive(Clone, Debug)]
pub struct PointGrid {
    radius: f32,
    cells: HashMap<[i32; 3], Vec<[f32; 3]>>,
}

impl PointGrid {
    /// Buckets `points` for queries of radius `radius` (> 0).
    pub fn new(points: &[[f32; 3]], radius: f32) -> Self {
        let mut cells: HashMap<[i32; 3], Vec<[f32; 3]>> = HashMap::new();
        for &p in points {
            cells.entry(Self::key(p, radius)).or_default().push(p);
        }
        PointGrid { radius, cells }
    }

    fn key(p: [f32; 3], r: f32) -> [i32; 3] {
        [(p[0] / r).floor() as i32, (p[1] / r).floor() as i32, (p[2] / r).floor() as i32]
    }

    /// True when some point lies within `radius` of `q` (distance <= radius).
    pub fn any_within(&self, q: [f32; 3]) -> bool {
        let k = Self::key(q, self.radius);
        let r2 = self.radius * self.radius;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = self.cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        if v.iter().any(|p| {
                            let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                            d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= r2
                        }) {
                            return true;
                        }
                    }
                }
            }
        }
        false
    }
}

/// Precision / recall counts of predicted points `pred` against ground truth
/// `gt` at threshold `tau` (paper, Table "Definition of Evaluation Metrics").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Counts {
    /// Predicted points within tau of a GT point.
    pub tp: usize,
    /// Predicted points farther than tau from every GT point.
    pub fp: usize,
    /// GT points farther than tau from every prediction.
    pub fn_: usize,
    /// GT points.
    pub gt: usize,
}

impl Counts {
    /// Counts for one frame (the metric definitions live in [`crate::eval::metrics`]).
    pub fn of(pred: &[[f32; 3]], gt: &[[f32; 3]], tau: f32) -> Counts {
        let g = crate::eval::metrics::geometric(pred, gt, tau);
        Counts { tp: g.tp, fp: g.fp, fn_: g.fn_, gt: gt.len() }
    }

    /// Adds another frame's counts.
    pub fn add(&mut self, o: &Counts) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
        self.gt += o.gt;
    }

    /// TP / (TP + FP).
    pub fn precision(&self) -> f64 {
        ratio(self.tp, self.tp + self.fp)
    }

    /// Paper's recall TP / (TP + FN) (TP counts predictions, FN counts GT points).
    pub fn recall_paper(&self) -> f64 {
        ratio(self.tp, self.tp + self.fn_)
    }

    /// Conventional recall: GT points within tau of a prediction / GT points.
    pub fn recall(&self) -> f64 {
        ratio(self.gt - self.fn_, self.gt)
    }
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_match_brute_force() {
        let mut rng = crate::sim::rng::Rng::new(3);
        let mut pts = |n: usize| -> Vec<[f32; 3]> {
            (0..n)
                .map(|_| [rng.range(0.0, 5.0) as f32, rng.range(-2.0, 2.0) as f32, rng.range(-1.0, 1.0) as f32])
                .collect()
        };
        let (pred, gt) = (pts(300), pts(500));
        for tau in [0.25f32, 0.5] {
            let near = |q: &[f32; 3], set: &[[f32; 3]]| {
                set.iter().any(|p| (0..3).map(|i| (p[i] - q[i]) * (p[i] - q[i])).sum::<f32>() <= tau * tau)
            };
            let tp = pred.iter().filter(|p| near(p, &gt)).count();
            let fn_ = gt.iter().filter(|q| !near(q, &pred)).count();
            let c = Counts::of(&pred, &gt, tau);
            assert_eq!((c.tp, c.fp, c.fn_), (tp, pred.len() - tp, fn_));
        }
    }
}
