//! Poses by time: each radar cube is matched to the pose whose stamp is
//! nearest to its own, within a tolerance (a cube without one is dropped by
//! the caller and counted). Shared by the bag reader and the node.

use super::msg::{Time, Transform};
use std::collections::VecDeque;

/// Default largest gap between a cube's stamp and its pose's: 1 ms
/// (simulated and replayed data stamp both with the same time).
pub const DEFAULT_TOLERANCE_NS: i64 = 1_000_000;

/// The most recent `capacity` poses (`world_from_radar`), in arrival order.
#[derive(Clone, Debug)]
pub struct PoseBuffer {
    poses: VecDeque<(Time, Transform)>,
    capacity: usize,
}

impl PoseBuffer {
    /// An empty buffer keeping at most `capacity` (>= 1) poses.
    pub fn new(capacity: usize) -> Self {
        PoseBuffer { poses: VecDeque::with_capacity(capacity.max(1)), capacity: capacity.max(1) }
    }

    /// Adds a pose, forgetting the oldest when full.
    pub fn insert(&mut self, stamp: Time, t: Transform) {
        if self.poses.len() == self.capacity {
            self.poses.pop_front();
        }
        self.poses.push_back((stamp, t));
    }

    /// Poses held.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True when no pose is held.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// The pose nearest to `stamp` if at most `tolerance_ns` away (the
    /// earlier one of two at the same distance).
    pub fn nearest(&self, stamp: Time, tolerance_ns: i64) -> Option<(Time, Transform)> {
        let gap = |t: &Time| (t.nanos() - stamp.nanos()).abs();
        self.poses.iter().filter(|(t, _)| gap(t) <= tolerance_ns).min_by_key(|(t, _)| (gap(t), t.nanos())).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tr(x: f64) -> Transform {
        Transform { translation: [x, 0.0, 0.0], rotation: [0.0, 0.0, 0.0, 1.0] }
    }

    #[test]
    fn the_nearest_pose_within_tolerance_wins() {
        let mut b = PoseBuffer::new(2);
        b.insert(Time::from_nanos(100), tr(1.0));
        b.insert(Time::from_nanos(200), tr(2.0));
        assert_eq!(b.nearest(Time::from_nanos(140), 50).unwrap().1, tr(1.0));
        assert_eq!(b.nearest(Time::from_nanos(160), 50).unwrap().1, tr(2.0));
        assert_eq!(b.nearest(Time::from_nanos(150), 50).unwrap().1, tr(1.0));
        assert_eq!(b.nearest(Time::from_nanos(300), 50), None);
        b.insert(Time::from_nanos(300), tr(3.0));
        assert_eq!(b.len(), 2);
        assert_eq!(b.nearest(Time::from_nanos(100), 0), None, "the oldest was forgotten");
    }
}
