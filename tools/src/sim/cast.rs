//! Per-frame ray casting against a [`Scene`] from the sensor origin: a view
//! that buckets the nearby solids (and wire chunks) by azimuth in the sensor
//! frame, so each ray tests only the few primitives around it.

use super::geom::{self, axpy, mat_t_vec, spherical, sub, V3};
use super::scene::{Material, Scene};
use semradiff_runtime::radar::Pose;

/// Azimuth bucket width, radians (1 degree).
const BUCKET: f64 = std::f64::consts::PI / 180.0;

/// What a ray can hit besides the terrain.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Item {
    Object(usize),
    /// Wire index and chunk index.
    WireChunk(usize, usize),
}

#[derive(Clone, Copy, Debug)]
struct Entry {
    item: Item,
    el: (f64, f64),
}

/// A surface hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Distance along the ray, metres.
    pub t: f64,
    /// Outward unit normal (world frame).
    pub normal: V3,
    /// Class index.
    pub class: u8,
    /// Radar material.
    pub material: Material,
}

/// The solids near one sensor pose, bucketed by sensor-frame azimuth.
#[derive(Debug)]
pub struct View<'s> {
    scene: &'s Scene,
    /// Sensor position (world).
    pub origin: V3,
    rotation: [[f64; 3]; 3],
    az0: f64,
    buckets: Vec<Vec<Entry>>,
    /// Items whose angular extent is unbounded (the sensor is inside their bounding sphere).
    everywhere: Vec<Entry>,
    max_range: f64,
}

/// Which primitives a view holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ViewKind {
    /// Include the analytic solids (poles, cross-arms).
    pub analytic: bool,
    /// Include wires.
    pub wires: bool,
}

impl<'s> View<'s> {
    /// Builds the view for `pose` (`world_from_sensor`), keeping items within
    /// `max_range` metres and within `el_max`/`az_max` (radians, half-widths).
    pub fn new(scene: &'s Scene, pose: &Pose, max_range: f64, el_max: f64, az_max: f64, kind: ViewKind) -> Self {
        let origin = pose.translation;
        let rotation = pose.rotation;
        let az0 = -az_max;
        let n = ((2.0 * az_max) / BUCKET).ceil() as usize + 1;
        let mut view =
            View { scene, origin, rotation, az0, buckets: vec![Vec::new(); n], everywhere: Vec::new(), max_range };
        let add = |item: Item, c: V3, r: f64, view: &mut View| {
            let local = mat_t_vec(&rotation, sub(c, origin));
            let (d, el, az) = spherical(local);
            if d - r > max_range {
                return;
            }
            if d <= r * 1.0001 + 1e-6 {
                view.everywhere.push(Entry { item, el: (-10.0, 10.0) });
                return;
            }
            let half = (r / d).asin();
            // Azimuth spread grows near the poles of the sphere (|el| -> 90 deg).
            let (el_lo, el_hi) = (el - half, el + half);
            if el_hi < -el_max || el_lo > el_max {
                return;
            }
            let cos_el = el_lo.abs().max(el_hi.abs()).min(1.55).cos();
            let az_half = if el_lo <= -1.55 || el_hi >= 1.55 { 10.0 } else { (half / cos_el).min(10.0) };
            let (a_lo, a_hi) = (az - az_half, az + az_half);
            if a_hi < -az_max || a_lo > az_max || local[0] + r < 0.0 {
                return;
            }
            let b0 = (((a_lo - view.az0) / BUCKET).floor().max(0.0)) as usize;
            let b1 = ((((a_hi - view.az0) / BUCKET).floor()) as isize).clamp(0, n as isize - 1) as usize;
            for b in b0.min(n - 1)..=b1 {
                view.buckets[b].push(Entry { item, el: (el_lo, el_hi) });
            }
        };
        for (i, o) in scene.objects.iter().enumerate() {
            if o.analytic && !kind.analytic {
                continue;
            }
            add(Item::Object(i), o.bound_c, o.bound_r, &mut view);
        }
        if kind.wires {
            for (w, wire) in scene.wires.iter().enumerate() {
                for (k, &(_, c, r)) in wire.chunks.iter().enumerate() {
                    // Margin for the LiDAR's beam footprint.
                    add(Item::WireChunk(w, k), c, r + 0.1, &mut view);
                }
            }
        }
        view
    }

    /// World direction of a sensor-frame direction.
    pub fn world_dir(&self, local: V3) -> V3 {
        geom::mat_vec(&self.rotation, local)
    }

    /// Sensor-frame coordinates of a world point.
    pub fn to_local(&self, p: V3) -> V3 {
        mat_t_vec(&self.rotation, sub(p, self.origin))
    }

    fn candidates(&self, el: f64, az: f64) -> impl Iterator<Item = &Entry> {
        let b = ((az - self.az0) / BUCKET).floor();
        let bucket: &[Entry] =
            if b >= 0.0 && (b as usize) < self.buckets.len() { &self.buckets[b as usize] } else { &[] };
        bucket.iter().chain(self.everywhere.iter()).filter(move |e| el >= e.el.0 && el <= e.el.1)
    }

    /// Every hit along the sensor-frame ray `(el, az)` up to and including the
    /// first one that stops the radar (terrain or a non-foliage solid), in
    /// order of distance, appended to `out`. Wires are not in radar views.
    pub fn radar_hits(&self, el: f64, az: f64, out: &mut Vec<Hit>) {
        let d = self.world_dir(geom::direction(el, az));
        let o = self.origin;
        let terrain_t = self.scene.terrain.ray(o, d, 0.05, self.max_range);
        let limit = terrain_t.unwrap_or(f64::INFINITY);
        let start = out.len();
        for e in self.candidates(el, az) {
            if let Item::Object(i) = e.item {
                let obj = &self.scene.objects[i];
                if let Some((t, n)) = obj.intersect(o, d, 0.05) {
                    if t < limit {
                        out.push(Hit { t, normal: n, class: obj.class, material: obj.material });
                    }
                }
            }
        }
        out[start..].sort_by(|a, b| a.t.total_cmp(&b.t));
        if let Some(stop) = out[start..].iter().position(|h| !h.material.radar_transparent()) {
            out.truncate(start + stop + 1);
            return;
        }
        if let Some(t) = terrain_t {
            let p = axpy(o, t, d);
            let material = if self.scene.terrain.is_crop(p[0], p[1]) { Material::Crop } else { Material::Soil };
            out.push(Hit { t, normal: self.scene.terrain.normal(p[0], p[1]), class: super::scene::GROUND, material });
        }
    }

    /// First hit of the sensor-frame ray `(el, az)` for a LiDAR beam with
    /// full divergence `divergence` (radians): wires count as hit when the
    /// beam passes within radius + footprint / 2 of their axis.
    pub fn lidar_hit(&self, el: f64, az: f64, divergence: f64) -> Option<Hit> {
        let d = self.world_dir(geom::direction(el, az));
        let o = self.origin;
        let mut best: Option<Hit> = self.scene.terrain.ray(o, d, 0.05, self.max_range).map(|t| Hit {
            t,
            normal: [0.0, 0.0, 1.0],
            class: super::scene::GROUND,
            material: Material::Soil,
        });
        let closer = |best: &Option<Hit>, t: f64| best.is_none_or(|b| t < b.t);
        for e in self.candidates(el, az) {
            match e.item {
                Item::Object(i) => {
                    let obj = &self.scene.objects[i];
                    if let Some((t, n)) = obj.intersect(o, d, 0.05) {
                        if closer(&best, t) {
                            best = Some(Hit { t, normal: n, class: obj.class, material: obj.material });
                        }
                    }
                }
                Item::WireChunk(w, k) => {
                    let wire = &self.scene.wires[w];
                    let first = wire.chunks[k].0;
                    let last = (first + super::scene::WIRE_CHUNK).min(wire.pts.len() - 1);
                    for j in first..last {
                        let (t, _, dist) = geom::ray_segment_closest(o, d, wire.pts[j], wire.pts[j + 1]);
                        if t > 0.05 && dist <= wire.radius + 0.5 * divergence * t && closer(&best, t) {
                            best = Some(Hit {
                                t,
                                normal: [0.0, 0.0, 1.0],
                                class: super::scene::WIRE,
                                material: Material::Wire,
                            });
                        }
                    }
                }
            }
        }
        best
    }

    /// Two-way radar power transmission from the sensor to world point `p`:
    /// 0 when the terrain or an opaque solid is in the way, else
    /// `foliage ^ (foliage crossings)`. `skip` names an object to ignore.
    pub fn transmission(&self, p: V3, foliage: f64, skip: Option<usize>) -> f64 {
        let o = self.origin;
        let v = sub(p, o);
        let dist = geom::norm(v);
        if dist < 1e-9 {
            return 1.0;
        }
        let d = geom::scale(v, 1.0 / dist);
        let stop = dist - 0.03;
        if self.scene.terrain.ray(o, d, 0.05, stop).is_some() {
            return 0.0;
        }
        let local = self.to_local(p);
        let (_, el, az) = spherical(local);
        let mut t = 1.0;
        for e in self.candidates(el, az) {
            if let Item::Object(i) = e.item {
                if Some(i) == skip {
                    continue;
                }
                let obj = &self.scene.objects[i];
                if let Some((th, _)) = obj.intersect(o, d, 0.05) {
                    if th < stop {
                        if obj.material.radar_transparent() {
                            t *= foliage;
                        } else {
                            return 0.0;
                        }
                    }
                }
            }
        }
        t
    }
}
