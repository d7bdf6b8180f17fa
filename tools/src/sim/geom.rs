//! Small 3-D vector helpers and ray / primitive intersections (f64, metres).

/// A 3-vector.
pub type V3 = [f64; 3];

/// `a + b`.
#[inline]
pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// `a - b`.
#[inline]
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `s a`.
#[inline]
pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// `a + s b`.
#[inline]
pub fn axpy(a: V3, s: f64, b: V3) -> V3 {
    [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]]
}

/// Dot product.
#[inline]
pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Cross product.
#[inline]
pub fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Euclidean norm.
#[inline]
pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

/// `a / |a|` (zero stays zero).
#[inline]
pub fn normalize(a: V3) -> V3 {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        a
    }
}

/// Row-major 3 x 3 matrix times vector.
#[inline]
pub fn mat_vec(m: &[[f64; 3]; 3], v: V3) -> V3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// Transposed matrix times vector.
#[inline]
pub fn mat_t_vec(m: &[[f64; 3]; 3], v: V3) -> V3 {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

/// Unit direction of spherical angles in the radar convention:
/// `(cos el cos az, cos el sin az, sin el)`.
#[inline]
pub fn direction(el: f64, az: f64) -> V3 {
    let (se, ce) = el.sin_cos();
    let (sa, ca) = az.sin_cos();
    [ce * ca, ce * sa, se]
}

/// `(range, elevation, azimuth)` of a point (radians).
#[inline]
pub fn spherical(p: V3) -> (f64, f64, f64) {
    let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
    (norm(p), p[2].atan2(rho), p[1].atan2(p[0]))
}

/// Entry distance of a ray (unit `d`) into a sphere, `None` if it misses or
/// the sphere is behind. Returns `(t_near, t_far)` with `t_far >= 0`.
#[inline]
pub fn ray_sphere(o: V3, d: V3, c: V3, r: f64) -> Option<(f64, f64)> {
    let oc = sub(o, c);
    let b = dot(oc, d);
    let cc = dot(oc, oc) - r * r;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let t1 = -b + s;
    if t1 < 0.0 {
        return None;
    }
    Some((-b - s, t1))
}

/// First intersection `t > t_min` of a ray with an axis-aligned ellipsoid
/// (centre `c`, semi-axes `radii`) and the outward unit normal there.
pub fn ray_ellipsoid(o: V3, d: V3, c: V3, radii: V3, t_min: f64) -> Option<(f64, V3)> {
    let oc = sub(o, c);
    let o2 = [oc[0] / radii[0], oc[1] / radii[1], oc[2] / radii[2]];
    let d2 = [d[0] / radii[0], d[1] / radii[1], d[2] / radii[2]];
    let a = dot(d2, d2);
    let b = dot(o2, d2);
    let cc = dot(o2, o2) - 1.0;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let t = [(-b - s) / a, (-b + s) / a].into_iter().find(|&t| t > t_min)?;
    let p = sub(axpy(o, t, d), c);
    let n = normalize([p[0] / (radii[0] * radii[0]), p[1] / (radii[1] * radii[1]), p[2] / (radii[2] * radii[2])]);
    Some((t, n))
}

/// First intersection `t > t_min` of a ray with a finite capped cylinder
/// with end caps (axis from `p0` along unit `axis`, length `len`, radius `r`) and the
/// outward unit normal there.
pub fn ray_cylinder(o: V3, d: V3, p0: V3, axis: V3, len: f64, r: f64, t_min: f64) -> Option<(f64, V3)> {
    let w = sub(o, p0);
    let (da, wa) = (dot(d, axis), dot(w, axis));
    let dp = axpy(d, -da, axis);
    let wp = axpy(w, -wa, axis);
    let a = dot(dp, dp);
    let mut best: Option<(f64, V3)> = None;
    let mut consider = |t: f64, n: V3| {
        if t > t_min && best.is_none_or(|(b, _)| t < b) {
            best = Some((t, n));
        }
    };
    if a > 1e-18 {
        let b = dot(wp, dp);
        let c = dot(wp, wp) - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let s = disc.sqrt();
            for t in [(-b - s) / a, (-b + s) / a] {
                let h = wa + t * da;
                if (0.0..=len).contains(&h) {
                    let radial = axpy(wp, t, dp);
                    consider(t, normalize(radial));
                }
            }
        }
    }
    if da.abs() > 1e-12 {
        for (h, sign) in [(0.0, -1.0), (len, 1.0)] {
            let t = (h - wa) / da;
            let radial = axpy(wp, t, dp);
            if dot(radial, radial) <= r * r {
                consider(t, scale(axis, sign));
            }
        }
    }
    best
}

/// Closest approach between a ray (unit `d`, `t >= 0`) and a segment
/// `a..b`: `(t_ray, s_segment in [0, 1], distance)`.
pub fn ray_segment_closest(o: V3, d: V3, a: V3, b: V3) -> (f64, f64, f64) {
    let u = sub(b, a);
    let w = sub(o, a);
    let uu = dot(u, u);
    let du = dot(d, u);
    let dw = dot(d, w);
    let uw = dot(u, w);
    let denom = uu - du * du;
    let mut s = if denom > 1e-12 { (uw - du * dw) / denom } else { 0.0 };
    s = s.clamp(0.0, 1.0);
    let mut t = (du * s - dw).max(0.0);
    // Re-project the segment parameter for the clamped t.
    if uu > 0.0 {
        s = ((dot(axpy(o, t, d), u) - dot(a, u)) / uu).clamp(0.0, 1.0);
        t = dot(sub(axpy(a, s, u), o), d).max(0.0);
    }
    let dist = norm(sub(axpy(o, t, d), axpy(a, s, u)));
    (t, s, dist)
}

/// Distance from point `p` to segment `a..b` and the segment parameter.
pub fn point_segment(p: V3, a: V3, b: V3) -> (f64, f64) {
    let u = sub(b, a);
    let uu = dot(u, u);
    let s = if uu > 0.0 { (dot(sub(p, a), u) / uu).clamp(0.0, 1.0) } else { 0.0 };
    (norm(sub(p, axpy(a, s, u))), s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cylinder_and_ellipsoid_hits() {
        // Vertical pole at x = 10, radius 0.2, 0..5 m.
        let hit = ray_cylinder([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 1.0], 5.0, 0.2, 0.0);
        let (t, n) = hit.unwrap();
        assert!((t - 9.8).abs() < 1e-9 && (n[0] + 1.0).abs() < 1e-9);
        // From above onto the cap.
        let (t, n) =
            ray_cylinder([10.0, 0.0, 9.0], [0.0, 0.0, -1.0], [10.0, 0.0, 0.0], [0.0, 0.0, 1.0], 5.0, 0.2, 0.0).unwrap();
        assert!((t - 4.0).abs() < 1e-9 && (n[2] - 1.0).abs() < 1e-9);
        assert!(
            ray_cylinder([0.0, 0.0, 6.0], [1.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 1.0], 5.0, 0.2, 0.0).is_none()
        );
        let (t, n) = ray_ellipsoid([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [10.0, 0.0, 0.0], [2.0, 1.0, 1.0], 0.0).unwrap();
        assert!((t - 8.0).abs() < 1e-9 && (n[0] + 1.0).abs() < 1e-9);
    }

    #[test]
    fn closest_approach() {
        let (t, s, d) = ray_segment_closest([0.0; 3], [1.0, 0.0, 0.0], [5.0, -1.0, 0.5], [5.0, 1.0, 0.5]);
        assert!((t - 5.0).abs() < 1e-9 && (s - 0.5).abs() < 1e-9 && (d - 0.5).abs() < 1e-9);
        let (r, el, az) = spherical(scale(direction(0.3, -0.2), 7.0));
        assert!((r - 7.0).abs() < 1e-12 && (el - 0.3).abs() < 1e-12 && (az + 0.2).abs() < 1e-12);
    }
}
