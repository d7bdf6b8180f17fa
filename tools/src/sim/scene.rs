//! Procedural agricultural scenes: terrain (gentle slopes, furrows, crop
//! rows), orchard trees (trunk + canopy), utility poles with cross-arms,
//! overhead conductors with catenary sag, slanting guy wires, bushes and
//! rocks; and the ray casts the radar and LiDAR models need.
//!
//! World frame: x east, y north, z up, metres. Everything is a pure function
//! of the seed and the extent (see [`Scene::generate`]).
//!
//! Classes (spec): 1 ground (terrain, crop rows, rocks), 2 tree (trunks,
//! canopies, bushes), 3 pole (poles, cross-arms), 4 wire (conductors and guy
//! wires). Crop rows are low vegetation that is part of the field surface, so
//! they are labelled ground; bushes are vegetation, so tree.

use super::geom::{self, add, axpy, dot, norm, normalize, sub, V3};
use super::rng::Rng;

/// Class index of the terrain, crop rows and rocks.
pub const GROUND: u8 = 1;
/// Class index of trunks, canopies and bushes.
pub const TREE: u8 = 2;
/// Class index of poles and cross-arms.
pub const POLE: u8 = 3;
/// Class index of conductors and guy wires.
pub const WIRE: u8 = 4;
/// Class names in index order (spec: 0 free .. 4 wire).
pub const CLASS_NAMES: [&str; 5] = ["free", "ground", "tree", "pole", "wire"];

/// Surface material: sets the radar backscatter of diffuse hits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Material {
    /// Bare or furrowed soil.
    Soil,
    /// Crop-row vegetation on the ground.
    Crop,
    /// Tree canopy or bush foliage (partly transparent to the radar).
    Foliage,
    /// Tree bark (trunks).
    Bark,
    /// Rock.
    Rock,
    /// Utility pole (wood / concrete).
    Pole,
    /// Conductor or guy wire.
    Wire,
}

impl Material {
    /// Foliage lets the radar through (attenuated); everything else stops it.
    pub fn radar_transparent(self) -> bool {
        matches!(self, Material::Foliage)
    }
}

/// A solid primitive.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    /// Finite cylinder from `p0` along unit `axis`, with end caps.
    Cylinder {
        /// Axis start.
        p0: V3,
        /// Unit axis.
        axis: V3,
        /// Length, metres.
        len: f64,
        /// Radius, metres.
        r: f64,
    },
    /// Axis-aligned ellipsoid.
    Ellipsoid {
        /// Centre.
        c: V3,
        /// Semi-axes.
        radii: V3,
    },
}

/// A labelled solid.
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    /// Geometry.
    pub shape: Shape,
    /// Class index.
    pub class: u8,
    /// Radar material.
    pub material: Material,
    /// Bounding sphere centre.
    pub bound_c: V3,
    /// Bounding sphere radius.
    pub bound_r: f64,
    /// Poles and cross-arms are sampled analytically by the radar model (too
    /// thin for its ray grid) and skipped by its ray cast.
    pub analytic: bool,
}

impl Object {
    fn new(shape: Shape, class: u8, material: Material, analytic: bool) -> Self {
        let (bound_c, bound_r) = match &shape {
            Shape::Cylinder { p0, axis, len, r } => (axpy(*p0, len / 2.0, *axis), (len / 2.0).hypot(*r)),
            Shape::Ellipsoid { c, radii } => (*c, radii[0].max(radii[1]).max(radii[2])),
        };
        Object { shape, class, material, bound_c, bound_r, analytic }
    }

    /// First hit `t > t_min` and outward normal.
    pub fn intersect(&self, o: V3, d: V3, t_min: f64) -> Option<(f64, V3)> {
        match &self.shape {
            Shape::Cylinder { p0, axis, len, r } => geom::ray_cylinder(o, d, *p0, *axis, *len, *r, t_min),
            Shape::Ellipsoid { c, radii } => geom::ray_ellipsoid(o, d, *c, *radii, t_min),
        }
    }

    /// Approximate unsigned distance from `p` to the surface.
    pub fn surface_distance(&self, p: V3) -> f64 {
        match &self.shape {
            Shape::Cylinder { p0, axis, len, r } => {
                let h = dot(sub(p, *p0), *axis);
                let radial = norm(axpy(sub(p, *p0), -h, *axis));
                let dh = if h < 0.0 {
                    -h
                } else if h > *len {
                    h - len
                } else {
                    0.0
                };
                let dr = radial - r;
                if dh > 0.0 {
                    dh.hypot(dr.max(0.0))
                } else {
                    dr.abs().min(h.min(len - h))
                }
            }
            Shape::Ellipsoid { c, radii } => {
                let q = sub(p, *c);
                let s = norm([q[0] / radii[0], q[1] / radii[1], q[2] / radii[2]]);
                let rmin = radii[0].min(radii[1]).min(radii[2]);
                let rmax = radii[0].max(radii[1]).max(radii[2]);
                // |s - 1| scaled by the semi-axis along q bounds the distance.
                let along = if s > 0.0 { norm(q) / s } else { rmin };
                ((s - 1.0).abs() * along).min((s - 1.0).abs() * rmax)
            }
        }
    }
}

/// A utility pole (analytic radar scatterer).
#[derive(Clone, Debug, PartialEq)]
pub struct Pole {
    /// Foot on the terrain.
    pub base: V3,
    /// Height above the foot, metres.
    pub height: f64,
    /// Radius, metres.
    pub radius: f64,
    /// Cross-arm end points and radius.
    pub crossarm: (V3, V3, f64),
}

/// An overhead conductor or guy wire: a polyline of short straight pieces.
#[derive(Clone, Debug, PartialEq)]
pub struct Wire {
    /// Vertices (>= 2).
    pub pts: Vec<V3>,
    /// Conductor radius, metres.
    pub radius: f64,
    /// Slanting guy wire (else a sagging conductor between poles).
    pub guy: bool,
    /// Bounding spheres of chunks of [`WIRE_CHUNK`] pieces: (first vertex, centre, radius).
    pub chunks: Vec<(usize, V3, f64)>,
}

/// Pieces per bounding-sphere chunk of a wire.
pub const WIRE_CHUNK: usize = 8;

impl Wire {
    fn new(pts: Vec<V3>, radius: f64, guy: bool) -> Self {
        let mut chunks = Vec::new();
        let mut i = 0;
        while i + 1 < pts.len() {
            let end = (i + WIRE_CHUNK).min(pts.len() - 1);
            let (a, b) = (pts[i], pts[end]);
            let c = geom::scale(add(a, b), 0.5);
            let r = pts[i..=end].iter().map(|p| norm(sub(*p, c))).fold(0.0, f64::max) + radius;
            chunks.push((i, c, r));
            i = end;
        }
        Wire { pts, radius, guy, chunks }
    }

    /// Distance from `p` to the wire's axis.
    pub fn axis_distance(&self, p: V3) -> f64 {
        self.pts.windows(2).map(|w| geom::point_segment(p, w[0], w[1]).0).fold(f64::INFINITY, f64::min)
    }
}

/// Crop-row and furrow layout of one field block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Block {
    /// Furrowed bare soil.
    Bare,
    /// Crop rows.
    Crop,
    /// Orchard rows (trees) on grass-like soil.
    Orchard,
}

/// Terrain height field (0.1 m grid, bilinear) with crop rows and furrows.
#[derive(Clone, Debug)]
pub struct Terrain {
    x0: f64,
    y0: f64,
    res: f64,
    nx: usize,
    ny: usize,
    h: Vec<f32>,
    /// Crop-row height above the soil at each grid node (0 outside crop rows), metres.
    crop: Vec<u8>,
    /// Upper bound of |grad h| (for safe ray-march steps).
    lipschitz: f64,
    /// Highest terrain point.
    pub h_max: f64,
}

impl Terrain {
    fn idx(&self, x: f64, y: f64) -> (usize, usize, f64, f64) {
        let fx = ((x - self.x0) / self.res).clamp(0.0, (self.nx - 1) as f64 - 1e-9);
        let fy = ((y - self.y0) / self.res).clamp(0.0, (self.ny - 1) as f64 - 1e-9);
        let (ix, iy) = (fx as usize, fy as usize);
        (ix, iy, fx - ix as f64, fy - iy as f64)
    }

    /// Terrain height at `(x, y)` (bilinear; clamped outside the grid).
    #[inline]
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let (ix, iy, tx, ty) = self.idx(x, y);
        let i = iy * self.nx + ix;
        let h = &self.h;
        let a = h[i] as f64 + (h[i + 1] as f64 - h[i] as f64) * tx;
        let b = h[i + self.nx] as f64 + (h[i + self.nx + 1] as f64 - h[i + self.nx] as f64) * tx;
        a + (b - a) * ty
    }

    /// Upward unit normal at `(x, y)`.
    pub fn normal(&self, x: f64, y: f64) -> V3 {
        let e = self.res;
        let gx = (self.height(x + e, y) - self.height(x - e, y)) / (2.0 * e);
        let gy = (self.height(x, y + e) - self.height(x, y - e)) / (2.0 * e);
        normalize([-gx, -gy, 1.0])
    }

    /// True where the surface is crop-row vegetation (>= 5 cm of crop).
    pub fn is_crop(&self, x: f64, y: f64) -> bool {
        let (ix, iy, _, _) = self.idx(x + 0.5 * self.res, y + 0.5 * self.res);
        self.crop[iy * self.nx + ix] >= 5
    }

    /// First terrain hit of the ray `o + t d` with `t_min < t <= t_max`.
    pub fn ray(&self, o: V3, d: V3, t_min: f64, t_max: f64) -> Option<f64> {
        let f = |t: f64| {
            let p = axpy(o, t, d);
            p[2] - self.height(p[0], p[1])
        };
        let mut t = t_min;
        // Skip to where the ray dips below the highest terrain point.
        let top = o[2] + t * d[2];
        if top > self.h_max {
            if d[2] >= 0.0 {
                return None;
            }
            t = (self.h_max - o[2]) / d[2];
        }
        if t > t_max {
            return None;
        }
        let speed = d[2].abs() + self.lipschitz * d[0].hypot(d[1]);
        let mut ft = f(t);
        if ft <= 0.0 {
            return Some(t.max(t_min));
        }
        loop {
            let step = (ft / speed).max(0.02);
            let t1 = t + step;
            if t1 > t_max {
                let f1 = f(t_max);
                if f1 > 0.0 {
                    return None;
                }
                return Some(self.bisect(&f, t, t_max));
            }
            let f1 = f(t1);
            if f1 <= 0.0 {
                return Some(self.bisect(&f, t, t1));
            }
            t = t1;
            ft = f1;
        }
    }

    fn bisect(&self, f: &dyn Fn(f64) -> f64, mut lo: f64, mut hi: f64) -> f64 {
        for _ in 0..10 {
            let mid = 0.5 * (lo + hi);
            if f(mid) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        hi
    }
}

/// Densities and sizes of the procedural content.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SceneParams {
    /// Bushes per square metre.
    pub bush_density: f64,
    /// Rocks per square metre.
    pub rock_density: f64,
    /// Isolated trees per square metre (outside orchards).
    pub lone_tree_density: f64,
}

impl Default for SceneParams {
    fn default() -> Self {
        SceneParams { bush_density: 1.0 / 600.0, rock_density: 1.0 / 250.0, lone_tree_density: 1.0 / 2500.0 }
    }
}

/// Where the trajectory starts: power lines are laid out so the drone meets them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LayoutHint {
    /// First pass start, world x/y.
    pub start: [f64; 2],
    /// First pass heading, radians (0 = +x).
    pub heading: f64,
}

/// A generated scene.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Height field.
    pub terrain: Terrain,
    /// Solids (trees, bushes, rocks, poles, cross-arms).
    pub objects: Vec<Object>,
    /// Poles (analytic radar model).
    pub poles: Vec<Pole>,
    /// Conductors and guy wires.
    pub wires: Vec<Wire>,
    /// `[x0, x1, y0, y1]`, metres.
    pub extent: [f64; 4],
}

/// Row direction and block layout of the field.
#[derive(Clone, Debug)]
struct Layout {
    dir: [f64; 2],
    /// Block boundaries along the row direction (u) and their types.
    blocks: Vec<(f64, Block)>,
    orchard_row: f64,
    crop_pitch: f64,
    crop_height: f64,
    crop_width: f64,
    furrow_amp: f64,
    furrow_pitch: f64,
    slopes: Vec<(f64, f64, f64, f64)>,
    tilt: [f64; 2],
}

impl Layout {
    fn uv(&self, x: f64, y: f64) -> (f64, f64) {
        let [c, s] = self.dir;
        (x * c + y * s, -x * s + y * c)
    }

    fn block(&self, u: f64) -> Block {
        let mut b = self.blocks[0].1;
        for &(start, kind) in &self.blocks {
            if u >= start {
                b = kind;
            }
        }
        b
    }

    fn base(&self, x: f64, y: f64) -> f64 {
        let mut h = self.tilt[0] * x + self.tilt[1] * y;
        for &(fx, fy, amp, ph) in &self.slopes {
            h += amp * (fx * x + fy * y + ph).sin();
        }
        h
    }

    /// (soil height incl. furrows, crop height above soil).
    fn surface(&self, x: f64, y: f64) -> (f64, f64) {
        let (u, v) = self.uv(x, y);
        let base = self.base(x, y);
        match self.block(u) {
            Block::Bare => (base + self.furrow_amp * (std::f64::consts::TAU * v / self.furrow_pitch).sin(), 0.0),
            Block::Orchard => (base + 0.3 * self.furrow_amp * (std::f64::consts::TAU * v / 1.3).sin(), 0.0),
            Block::Crop => {
                let d = (v / self.crop_pitch).rem_euclid(1.0) - 0.5;
                let dm = d.abs() * self.crop_pitch;
                let along = 0.75 + 0.25 * (u * 0.37 + v * 0.11).sin() * (u * 1.3).cos();
                let crop = if dm < self.crop_width / 2.0 {
                    let c = (std::f64::consts::PI * dm / self.crop_width).cos();
                    self.crop_height * along * c * c
                } else {
                    0.0
                };
                (base + 0.5 * self.furrow_amp * (std::f64::consts::TAU * v / self.crop_pitch).cos(), crop)
            }
        }
    }
}

/// Catenary with midspan sag `sag` (metres below the chord) between `a` and `b`,
/// sampled every ~`step` metres.
pub fn catenary(a: V3, b: V3, sag: f64, step: f64) -> Vec<V3> {
    let span = (b[0] - a[0]).hypot(b[1] - a[1]).max(1e-6);
    // sag = c (cosh(L / 2c) - 1): solve for the catenary parameter c.
    let (mut lo, mut hi) = (0.01 * span, 1e6);
    for _ in 0..200 {
        let mid = (lo * hi).sqrt();
        let s = mid * ((span / (2.0 * mid)).cosh() - 1.0);
        if s > sag {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let c = (lo * hi).sqrt();
    let n = ((span / step).ceil() as usize).max(2);
    (0..=n)
        .map(|i| {
            let t = i as f64 / n as f64;
            let x = (t - 0.5) * span;
            let drop = c * ((span / (2.0 * c)).cosh() - (x / c).cosh());
            let p = add(a, geom::scale(sub(b, a), t));
            [p[0], p[1], p[2] - drop]
        })
        .collect()
}

impl Scene {
    /// Generates the scene over `extent = [x0, x1, y0, y1]` (world metres)
    /// from `seed`; the first power line crosses the first pass of `hint`
    /// 30..50 m after its start, and a second one may run alongside it.
    pub fn generate(seed: u64, extent: [f64; 4], hint: LayoutHint, params: &SceneParams) -> Scene {
        let mut rng = Rng::stream(seed, b"layout", 0);
        let heading = hint.heading + rng.range(-0.12, 0.12);
        let dir = [heading.cos(), heading.sin()];
        let mut blocks = Vec::new();
        let mut u = -2000.0;
        // Block sequence along the rows, starting near the first pass.
        let (u_start, _) = (hint.start[0] * dir[0] + hint.start[1] * dir[1], 0.0);
        let kinds = [Block::Crop, Block::Orchard, Block::Bare, Block::Orchard, Block::Crop];
        blocks.push((u, Block::Crop));
        u = u_start + rng.range(8.0, 18.0);
        let mut k = rng.below(kinds.len() as u64) as usize;
        while u < u_start + 4000.0 {
            blocks.push((u, kinds[k % kinds.len()]));
            k += 1 + rng.below(2) as usize;
            u += rng.range(25.0, 55.0);
        }
        let slopes = (0..4)
            .map(|_| {
                let wl = rng.range(50.0, 220.0);
                let th = rng.range(0.0, std::f64::consts::TAU);
                let k = std::f64::consts::TAU / wl;
                (k * th.cos(), k * th.sin(), rng.range(0.2, 1.0) * wl / 150.0, rng.range(0.0, std::f64::consts::TAU))
            })
            .collect();
        let tilt_dir = rng.range(0.0, std::f64::consts::TAU);
        let tilt_mag = rng.range(0.0, 0.02);
        let layout = Layout {
            dir,
            blocks,
            orchard_row: rng.range(5.0, 7.0),
            crop_pitch: rng.range(0.7, 1.0),
            crop_height: rng.range(0.25, 0.5),
            crop_width: rng.range(0.35, 0.55),
            furrow_amp: rng.range(0.02, 0.05),
            furrow_pitch: rng.range(0.6, 0.9),
            slopes,
            tilt: [tilt_mag * tilt_dir.cos(), tilt_mag * tilt_dir.sin()],
        };
        let terrain = build_terrain(&layout, extent);
        let mut scene = Scene { terrain, objects: Vec::new(), poles: Vec::new(), wires: Vec::new(), extent };
        let mut corridors: Vec<(V3, V3)> = Vec::new();
        scene.power_lines(seed, hint, &mut corridors);
        scene.trees(seed, &layout, &corridors, params);
        scene.clutter(seed, &corridors, params);
        scene
    }

    /// An empty world: flat terrain at `ground_z` over `extent`, nothing else
    /// (for tests and calibration).
    pub fn flat(extent: [f64; 4], ground_z: f64) -> Scene {
        let res = (extent[1] - extent[0]).max(extent[3] - extent[2]).max(1.0);
        let terrain = Terrain {
            x0: extent[0],
            y0: extent[2],
            res,
            nx: 2,
            ny: 2,
            h: vec![ground_z as f32; 4],
            crop: vec![0; 4],
            lipschitz: 1e-3,
            h_max: ground_z + 1e-3,
        };
        Scene { terrain, objects: Vec::new(), poles: Vec::new(), wires: Vec::new(), extent }
    }

    fn inside(&self, x: f64, y: f64, margin: f64) -> bool {
        let [x0, x1, y0, y1] = self.extent;
        x >= x0 + margin && x <= x1 - margin && y >= y0 + margin && y <= y1 - margin
    }

    /// Adds a pole with cross-arm; `across` is the horizontal unit direction of the arm.
    pub fn add_pole(&mut self, x: f64, y: f64, height: f64, radius: f64, across: [f64; 2]) -> usize {
        let z = self.terrain.height(x, y);
        let base = [x, y, z - 0.3];
        let height = height + 0.3;
        self.objects.push(Object::new(
            Shape::Cylinder { p0: base, axis: [0.0, 0.0, 1.0], len: height, r: radius },
            POLE,
            Material::Pole,
            true,
        ));
        let arm_z = base[2] + height - 0.35;
        let half = 0.9;
        let a = [x - across[0] * half, y - across[1] * half, arm_z];
        let b = [x + across[0] * half, y + across[1] * half, arm_z];
        self.objects.push(Object::new(
            Shape::Cylinder { p0: a, axis: [across[0], across[1], 0.0], len: 2.0 * half, r: 0.05 },
            POLE,
            Material::Pole,
            true,
        ));
        self.poles.push(Pole { base: [x, y, z], height: height - 0.3, radius, crossarm: (a, b, 0.05) });
        self.poles.len() - 1
    }

    /// Adds a conductor or guy wire through `pts`.
    pub fn add_wire(&mut self, pts: Vec<V3>, radius: f64, guy: bool) {
        self.wires.push(Wire::new(pts, radius, guy));
    }

    /// Adds a tree: trunk (bark) and canopy (foliage), both class tree.
    pub fn add_tree(&mut self, x: f64, y: f64, trunk_h: f64, trunk_r: f64, canopy: V3) {
        let z = self.terrain.height(x, y) - 0.2;
        self.objects.push(Object::new(
            Shape::Cylinder { p0: [x, y, z], axis: [0.0, 0.0, 1.0], len: trunk_h + 0.2 + 0.4 * canopy[2], r: trunk_r },
            TREE,
            Material::Bark,
            false,
        ));
        let c = [x, y, z + 0.2 + trunk_h + canopy[2]];
        self.objects.push(Object::new(Shape::Ellipsoid { c, radii: canopy }, TREE, Material::Foliage, false));
    }

    fn power_lines(&mut self, seed: u64, hint: LayoutHint, corridors: &mut Vec<(V3, V3)>) {
        let mut rng = Rng::stream(seed, b"power", 0);
        let [x0, x1, y0, y1] = self.extent;
        let diag = (x1 - x0).hypot(y1 - y0);
        let fwd = [hint.heading.cos(), hint.heading.sin()];
        let mut lines = Vec::new();
        // Line 1 crosses the first pass ahead of the start.
        let along = rng.range(30.0, 50.0);
        let cross_at = [hint.start[0] + fwd[0] * along, hint.start[1] + fwd[1] * along];
        lines.push((cross_at, hint.heading + std::f64::consts::FRAC_PI_2 + rng.range(-0.35, 0.35)));
        // Line 2 (most scenes) runs roughly alongside the first pass, 12..20 m to one side.
        if rng.chance(0.7) {
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 } * rng.range(12.0, 20.0);
            let p = [hint.start[0] - fwd[1] * side, hint.start[1] + fwd[0] * side];
            lines.push((p, hint.heading + rng.range(-0.15, 0.15)));
        }
        for (p, ang) in lines {
            let dir = [ang.cos(), ang.sin()];
            let across = [-dir[1], dir[0]];
            let spacing = rng.range(32.0, 45.0);
            let height = rng.range(8.0, 11.0);
            let radius = rng.range(0.11, 0.15);
            let offset = rng.range(-0.5, 0.5) * spacing;
            let n = (diag / spacing).ceil() as i64 + 1;
            let mut ids = Vec::new();
            for k in -n..=n {
                let s = offset + k as f64 * spacing + rng.range(-2.0, 2.0);
                let (x, y) = (p[0] + dir[0] * s, p[1] + dir[1] * s);
                if !self.inside(x, y, 2.0) {
                    continue;
                }
                let h = height + rng.range(-0.4, 0.4);
                let id = self.add_pole(x, y, h, radius, across);
                ids.push(id);
            }
            if ids.len() >= 2 {
                let first = self.poles[ids[0]].base;
                let last = self.poles[*ids.last().unwrap_or(&0)].base;
                corridors.push((first, last));
            }
            let wire_r = rng.range(0.007, 0.012);
            let sag = rng.range(0.6, 1.6);
            for pair in ids.windows(2) {
                let (a, b) = (&self.poles[pair[0]], &self.poles[pair[1]]);
                let ends = |p: &Pole| {
                    let (ca, cb, _) = p.crossarm;
                    let top = [p.base[0], p.base[1], p.base[2] + p.height];
                    [
                        [ca[0] + across[0] * 0.05, ca[1] + across[1] * 0.05, ca[2] + 0.06],
                        [cb[0] - across[0] * 0.05, cb[1] - across[1] * 0.05, cb[2] + 0.06],
                        top,
                    ]
                };
                let (ea, eb) = (ends(a), ends(b));
                for c in 0..3 {
                    let s = sag * rng.range(0.9, 1.1);
                    self.add_wire(catenary(ea[c], eb[c], s, 0.5), wire_r, false);
                }
            }
            // Guy wires: at both ends of the line and at some poles in between.
            for (j, &id) in ids.iter().enumerate() {
                let end = j == 0 || j + 1 == ids.len();
                if !(end || rng.chance(0.25)) {
                    continue;
                }
                let pole = self.poles[id].clone();
                let sign = if j == 0 {
                    -1.0
                } else if end || rng.chance(0.5) {
                    1.0
                } else {
                    -1.0
                };
                let g = if end || rng.chance(0.5) { dir } else { across };
                let dist = pole.height * rng.range(0.5, 0.7);
                let (ax, ay) = (pole.base[0] + sign * g[0] * dist, pole.base[1] + sign * g[1] * dist);
                let az = self.terrain.height(ax, ay) - 0.05;
                let top = [pole.base[0], pole.base[1], pole.base[2] + pole.height - 0.6];
                let anchor = [ax, ay, az];
                let len = norm(sub(anchor, top));
                let n = ((len / 0.5).ceil() as usize).max(2);
                let pts = (0..=n).map(|i| add(top, geom::scale(sub(anchor, top), i as f64 / n as f64))).collect();
                self.add_wire(pts, 0.006, true);
            }
        }
    }

    fn near_corridor(corridors: &[(V3, V3)], x: f64, y: f64, clearance: f64) -> bool {
        corridors.iter().any(|(a, b)| {
            let (d, _) = geom::point_segment([x, y, 0.0], [a[0], a[1], 0.0], [b[0], b[1], 0.0]);
            d < clearance
        })
    }

    fn trees(&mut self, seed: u64, layout: &Layout, corridors: &[(V3, V3)], params: &SceneParams) {
        let mut rng = Rng::stream(seed, b"trees", 0);
        let [x0, x1, y0, y1] = self.extent;
        let [c, s] = layout.dir;
        // Orchard rows: walk the (u, v) lattice covering the extent.
        let corners = [[x0, y0], [x1, y0], [x0, y1], [x1, y1]];
        let (mut umin, mut umax, mut vmin, mut vmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for [x, y] in corners {
            let (u, v) = layout.uv(x, y);
            umin = umin.min(u);
            umax = umax.max(u);
            vmin = vmin.min(v);
            vmax = vmax.max(v);
        }
        let row = layout.orchard_row;
        let pitch = rng.range(3.5, 5.0);
        let mut v = (vmin / row).floor() * row + 0.5 * row;
        while v < vmax {
            let mut u = umin;
            while u < umax {
                let (x, y) = (u * c - v * s, u * s + v * c);
                let (du, dv) = (rng.range(-0.3, 0.3), rng.range(-0.25, 0.25));
                let size = rng.range(0.6, 1.25);
                let missing = rng.chance(0.08);
                let (uu, vv) = (u + du, v + dv);
                let (xx, yy) = (uu * c - vv * s, uu * s + vv * c);
                if layout.block(uu) == Block::Orchard
                    && !missing
                    && self.inside(x, y, 1.0)
                    && !Self::near_corridor(corridors, xx, yy, 4.5)
                {
                    self.add_tree(
                        xx,
                        yy,
                        rng.range(0.6, 1.4) * size,
                        rng.range(0.07, 0.14) * size,
                        [rng.range(1.2, 2.0) * size, rng.range(1.2, 2.0) * size, rng.range(0.9, 1.8) * size],
                    );
                }
                u += pitch;
            }
            v += row;
        }
        // Isolated trees anywhere but orchards.
        let area = (x1 - x0) * (y1 - y0);
        let n = (area * params.lone_tree_density).round() as usize;
        for _ in 0..n {
            let (x, y) = (rng.range(x0, x1), rng.range(y0, y1));
            let size = rng.range(0.8, 1.6);
            let (trunk_h, trunk_r) = (rng.range(1.2, 2.5) * size, rng.range(0.12, 0.25) * size);
            let canopy = [rng.range(1.5, 2.8) * size, rng.range(1.5, 2.8) * size, rng.range(1.3, 2.5) * size];
            if layout.block(layout.uv(x, y).0) != Block::Orchard && !Self::near_corridor(corridors, x, y, 6.0) {
                self.add_tree(x, y, trunk_h, trunk_r, canopy);
            }
        }
    }

    fn clutter(&mut self, seed: u64, corridors: &[(V3, V3)], params: &SceneParams) {
        let mut rng = Rng::stream(seed, b"clutter", 0);
        let [x0, x1, y0, y1] = self.extent;
        let area = (x1 - x0) * (y1 - y0);
        let bushes = (area * params.bush_density).round() as usize;
        for _ in 0..bushes {
            let (x, y) = (rng.range(x0, x1), rng.range(y0, y1));
            let radii = [rng.range(0.4, 1.2), rng.range(0.4, 1.2), rng.range(0.3, 0.9)];
            if Self::near_corridor(corridors, x, y, 1.5) {
                continue;
            }
            let c = [x, y, self.terrain.height(x, y) + 0.55 * radii[2]];
            self.objects.push(Object::new(Shape::Ellipsoid { c, radii }, TREE, Material::Foliage, false));
        }
        let rocks = (area * params.rock_density).round() as usize;
        for _ in 0..rocks {
            let (x, y) = (rng.range(x0, x1), rng.range(y0, y1));
            let r = rng.range(0.15, 0.5);
            let radii = [r * rng.range(0.8, 1.3), r * rng.range(0.8, 1.3), r * rng.range(0.5, 0.9)];
            let c = [x, y, self.terrain.height(x, y) + 0.1 * radii[2]];
            self.objects.push(Object::new(Shape::Ellipsoid { c, radii }, GROUND, Material::Rock, false));
        }
    }

    /// Unsigned distance from world point `p` to the nearest surface of `class`
    /// (terrain: vertical distance; wires: distance to the axis minus radius).
    pub fn class_distance(&self, p: V3, class: u8) -> f64 {
        let mut best = f64::INFINITY;
        if class == GROUND {
            best = (p[2] - self.terrain.height(p[0], p[1])).abs();
        }
        if class == WIRE {
            for w in &self.wires {
                best = best.min((w.axis_distance(p) - w.radius).max(0.0));
            }
        }
        for o in self.objects.iter().filter(|o| o.class == class) {
            if norm(sub(p, o.bound_c)) - o.bound_r > best {
                continue;
            }
            best = best.min(o.surface_distance(p));
        }
        best
    }
}

fn build_terrain(layout: &Layout, extent: [f64; 4]) -> Terrain {
    let res = 0.1;
    let [x0, x1, y0, y1] = extent;
    let nx = ((x1 - x0) / res).ceil() as usize + 2;
    let ny = ((y1 - y0) / res).ceil() as usize + 2;
    let mut h = vec![0f32; nx * ny];
    let mut crop = vec![0u8; nx * ny];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 8);
    let rows_per = ny.div_ceil(threads);
    std::thread::scope(|scope| {
        for (chunk, (hs, cs)) in h.chunks_mut(rows_per * nx).zip(crop.chunks_mut(rows_per * nx)).enumerate() {
            scope.spawn(move || {
                for (k, (hv, cv)) in hs.iter_mut().zip(cs.iter_mut()).enumerate() {
                    let (ix, iy) = (k % nx, chunk * rows_per + k / nx);
                    let (x, y) = (x0 + ix as f64 * res, y0 + iy as f64 * res);
                    let (soil, c) = layout.surface(x, y);
                    *hv = (soil + c) as f32;
                    *cv = (c * 100.0).round().clamp(0.0, 255.0) as u8;
                }
            });
        }
    });
    let mut lip: f64 = 0.0;
    let mut h_max = f64::MIN;
    for iy in 0..ny {
        for ix in 0..nx {
            let v = h[iy * nx + ix] as f64;
            h_max = h_max.max(v);
            if ix + 1 < nx {
                lip = lip.max((h[iy * nx + ix + 1] as f64 - v).abs() / res);
            }
            if iy + 1 < ny {
                lip = lip.max((h[(iy + 1) * nx + ix] as f64 - v).abs() / res);
            }
        }
    }
    Terrain { x0, y0, res, nx, ny, h, crop, lipschitz: lip * std::f64::consts::SQRT_2 + 1e-3, h_max: h_max + 1e-3 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catenary_has_the_requested_sag() {
        let (a, b) = ([0.0, 0.0, 10.0], [40.0, 0.0, 10.0]);
        let pts = catenary(a, b, 1.2, 0.5);
        assert!((pts[0][2] - 10.0).abs() < 1e-9 && (pts.last().unwrap()[2] - 10.0).abs() < 1e-9);
        let mid = pts[pts.len() / 2];
        assert!((mid[0] - 20.0).abs() < 1e-9 && (10.0 - mid[2] - 1.2).abs() < 1e-6, "{mid:?}");
        // A catenary is flatter than a parabola near the ends only marginally: symmetric and convex.
        for w in pts.windows(3) {
            assert!(w[1][2] <= 0.5 * (w[0][2] + w[2][2]) + 1e-9);
        }
    }

    #[test]
    fn generation_is_deterministic_and_rays_hit_the_terrain() {
        let hint = LayoutHint { start: [0.0, 0.0], heading: 0.3 };
        let a = Scene::generate(9, [-60.0, 120.0, -60.0, 80.0], hint, &SceneParams::default());
        let b = Scene::generate(9, [-60.0, 120.0, -60.0, 80.0], hint, &SceneParams::default());
        assert_eq!(a.objects, b.objects);
        assert_eq!(a.wires, b.wires);
        assert!(!a.poles.is_empty() && !a.wires.is_empty());
        assert!(a.objects.iter().any(|o| o.class == TREE));
        for (x, y) in [(5.0, 3.0), (30.0, -10.0), (-20.0, 40.0)] {
            let o = [x - 10.0, y, a.terrain.height(x, y) + 8.0];
            let d = normalize(sub([x, y, a.terrain.height(x, y)], o));
            let t = a.terrain.ray(o, d, 0.0, 100.0).unwrap();
            let p = axpy(o, t, d);
            assert!((p[2] - a.terrain.height(p[0], p[1])).abs() < 1e-3, "{p:?}");
        }
    }
}
