//! SE(3) poses `world_from_radar` (TUM convention) and the rigid transforms
//! that align a past frame's points with the current frame.

use crate::error::{Error, Result};
pub use crate::kernels::prep::geometry::Transform;
use crate::math;

/// Accepted deviation of a quaternion's norm from 1 before it is a bad input.
/// Within it the quaternion is renormalised.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// A rigid transform `world_from_radar`: `p_world = rotation p_radar + translation`.
/// Metres; `rotation` is row-major 3 x 3, orthonormal.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Pose {
    /// Rotation matrix, row-major.
    pub rotation: [[f64; 3]; 3],
    /// Translation, metres.
    pub translation: [f64; 3],
}

impl Pose {
    /// The identity pose.
    pub const IDENTITY: Pose =
        Pose { rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], translation: [0.0; 3] };

    /// From a translation (metres) and a quaternion `(qx, qy, qz, qw)` as in
    /// the TUM format. Non-finite values, or a norm off 1 by more than
    /// [`QUATERNION_NORM_TOLERANCE`], are errors.
    pub fn from_translation_quaternion(t: [f64; 3], q: [f64; 4]) -> Result<Pose> {
        if !t.iter().chain(q.iter()).all(|v| v.is_finite()) {
            return Err(Error::BadPose { reason: "non-finite translation or quaternion" });
        }
        let norm = math::f64::sqrt(q.iter().map(|v| v * v).sum::<f64>());
        if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
            return Err(Error::BadPose { reason: "quaternion norm differs from 1 beyond tolerance" });
        }
        let [x, y, z, w] = q.map(|v| v / norm);
        let rotation = [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
            [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
            [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
        ];
        Ok(Pose { rotation, translation: t })
    }

    /// A pure translation (metres).
    pub fn from_translation(t: [f64; 3]) -> Pose {
        Pose { translation: t, ..Pose::IDENTITY }
    }

    /// Checks that every entry is finite and the rotation is a proper
    /// rotation: orthonormal (1e-6) with determinant +1 (a reflection would
    /// mirror every frame).
    pub fn validate(&self) -> Result<()> {
        let r = &self.rotation;
        if !r.iter().flatten().chain(self.translation.iter()).all(|v| v.is_finite()) {
            return Err(Error::BadPose { reason: "non-finite rotation or translation" });
        }
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                if (dot - want).abs() > 1e-6 {
                    return Err(Error::BadPose { reason: "rotation is not orthonormal" });
                }
            }
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if det < 0.0 {
            return Err(Error::BadPose { reason: "rotation is a reflection (determinant -1)" });
        }
        Ok(())
    }

    /// The inverse transform (`radar_from_world`).
    pub fn inverse(&self) -> Pose {
        let r = &self.rotation;
        let rt: [[f64; 3]; 3] = core::array::from_fn(|i| core::array::from_fn(|j| r[j][i]));
        let t = self.translation;
        let translation = core::array::from_fn(|i| -(rt[i][0] * t[0] + rt[i][1] * t[1] + rt[i][2] * t[2]));
        Pose { rotation: rt, translation }
    }

    /// Composition `self * other` (apply `other` first).
    pub fn compose(&self, other: &Pose) -> Pose {
        let (a, b) = (&self.rotation, &other.rotation);
        let rotation = core::array::from_fn(|i| core::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()));
        let t = other.translation;
        let translation =
            core::array::from_fn(|i| a[i][0] * t[0] + a[i][1] * t[1] + a[i][2] * t[2] + self.translation[i]);
        Pose { rotation, translation }
    }

    /// The transform taking points of the frame at `past` into the frame at
    /// `current`: `current^-1 * past` (paper: p_K = T_K^-1 T_i p_i).
    pub fn relative(current: &Pose, past: &Pose) -> Transform {
        Transform::from_pose(&current.inverse().compose(past))
    }
}

impl Transform {
    /// Rounds a pose to f32.
    pub fn from_pose(p: &Pose) -> Transform {
        let m = core::array::from_fn(|i| {
            let r = p.rotation[i];
            [r[0] as f32, r[1] as f32, r[2] as f32, p.translation[i] as f32]
        });
        Transform { m }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yaw(deg: f64, t: [f64; 3]) -> Pose {
        let h = deg.to_radians() / 2.0;
        Pose::from_translation_quaternion(t, [0.0, 0.0, h.sin(), h.cos()]).unwrap()
    }

    #[test]
    fn quaternion_to_rotation() {
        let p = yaw(90.0, [1.0, 2.0, 3.0]);
        p.validate().unwrap();
        let t = Transform::from_pose(&p);
        let q = t.apply([1.0, 0.0, 0.0]);
        assert!((q[0] - 1.0).abs() < 1e-6 && (q[1] - 3.0).abs() < 1e-6 && (q[2] - 3.0).abs() < 1e-6);
    }

    #[test]
    fn relative_undoes_motion() {
        let past = yaw(10.0, [0.0, 0.0, 5.0]);
        let current = yaw(30.0, [2.0, 1.0, 5.5]);
        // A world point seen from both frames.
        let world = [12.0, 3.0, 1.0];
        let in_past = Transform::from_pose(&past.inverse()).apply(world);
        let in_current = Transform::from_pose(&current.inverse()).apply(world);
        let moved = Pose::relative(&current, &past).apply(in_past);
        for i in 0..3 {
            assert!((moved[i] - in_current[i]).abs() < 1e-5);
        }
    }

    #[test]
    fn a_reflection_is_not_a_pose() {
        let mut p = yaw(30.0, [1.0, 0.0, 0.0]);
        p.validate().unwrap();
        p.rotation[2] = p.rotation[2].map(|v| -v);
        assert_eq!(p.validate(), Err(Error::BadPose { reason: "rotation is a reflection (determinant -1)" }));
    }

    #[test]
    fn bad_quaternions() {
        assert!(Pose::from_translation_quaternion([0.0; 3], [0.0, 0.0, 0.0, 1.0005]).is_ok());
        assert_eq!(
            Pose::from_translation_quaternion([0.0; 3], [0.0, 0.0, 0.0, 1.01]),
            Err(Error::BadPose { reason: "quaternion norm differs from 1 beyond tolerance" })
        );
        assert!(Pose::from_translation_quaternion([f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]).is_err());
        let mut p = Pose::IDENTITY;
        p.rotation[0][0] = 2.0;
        assert!(p.validate().is_err());
    }
}
