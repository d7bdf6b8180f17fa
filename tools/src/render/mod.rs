//! PNG views of a dataset frame: bird's-eye and side views of the ground
//! truth (paper colours: ground blue, tree green, pole pink, wire red), of
//! the radar cube (max projection, dB above the noise floor) and of the CFAR
//! detections, plus the cube's native range-azimuth and range-elevation
//! max projections. A small software rasteriser; PNG encoding by `png`.

pub mod font;

use crate::dataset::check::detection_points;
use crate::dataset::{FrameData, CLASS_COLOURS};
use anyhow::Result;
use semradiff_runtime::radar::{BinSpacing, SensorGeometry};
use std::path::Path;

/// An RGB image.
#[derive(Clone, Debug, PartialEq)]
pub struct Canvas {
    /// Width, pixels.
    pub w: usize,
    /// Height, pixels.
    pub h: usize,
    /// Row-major RGB pixels.
    pub px: Vec<[u8; 3]>,
}

impl Canvas {
    /// A `w x h` canvas filled with `bg`.
    pub fn new(w: usize, h: usize, bg: [u8; 3]) -> Canvas {
        Canvas { w, h, px: vec![bg; w * h] }
    }

    /// Sets a pixel (ignored outside).
    #[inline]
    pub fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            self.px[y as usize * self.w + x as usize] = c;
        }
    }

    /// A filled `size x size` square centred at `(x, y)`.
    pub fn dot(&mut self, x: i64, y: i64, size: i64, c: [u8; 3]) {
        let h = size / 2;
        for dy in -h..size - h {
            for dx in -h..size - h {
                self.set(x + dx, y + dy, c);
            }
        }
    }

    /// A line (Bresenham).
    pub fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text in the 5 x 7 font, `scale` pixels per font pixel; returns the width drawn.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3], scale: i64) -> i64 {
        let mut cx = x;
        for ch in s.chars() {
            let g = font::glyph(ch).or_else(|| font::glyph('?')).unwrap_or([0; 7]);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0b10000 >> col) != 0 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                self.set(cx + col * scale + sx, y + row as i64 * scale + sy, c);
                            }
                        }
                    }
                }
            }
            cx += 6 * scale;
        }
        cx - x
    }

    /// Copies `other` with its top-left corner at `(x, y)`.
    pub fn blit(&mut self, other: &Canvas, x: usize, y: usize) {
        for row in 0..other.h {
            for col in 0..other.w {
                self.set((x + col) as i64, (y + row) as i64, other.px[row * other.w + col]);
            }
        }
    }

    /// Encodes as an 8-bit RGB PNG.
    pub fn png_bytes(&self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.w as u32, self.h as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header()?;
            let data: Vec<u8> = self.px.iter().flatten().copied().collect();
            writer.write_image_data(&data)?;
        }
        Ok(out)
    }

    /// Writes a PNG file (atomically: [`crate::io::out_dir::write_file_atomic`]).
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::io::out_dir::write_file_atomic(path, &self.png_bytes()?)
    }
}

/// Inferno-like colour map, `t` in [0, 1].
pub fn colormap(t: f64) -> [u8; 3] {
    const STOPS: [[f64; 3]; 6] = [
        [0.0, 0.0, 4.0],
        [40.0, 11.0, 84.0],
        [101.0, 21.0, 110.0],
        [188.0, 55.0, 84.0],
        [249.0, 142.0, 9.0],
        [252.0, 255.0, 164.0],
    ];
    let t = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (t.floor() as usize).min(STOPS.len() - 2);
    let f = t - i as f64;
    std::array::from_fn(|k| (STOPS[i][k] + (STOPS[i + 1][k] - STOPS[i][k]) * f).round() as u8)
}

/// Metres per pixel of the Cartesian panels.
pub const RES: f64 = 0.1;
const BG: [u8; 3] = [16, 16, 20];
const GRID: [u8; 3] = [60, 60, 68];
const TEXT: [u8; 3] = [230, 230, 230];
const CFAR: [u8; 3] = [255, 255, 0];

/// Extents of the Cartesian panels (radar frame, metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Extent {
    /// x range (forward).
    pub x: (f64, f64),
    /// y range (left).
    pub y: (f64, f64),
    /// z range (up).
    pub z: (f64, f64),
}

impl Extent {
    /// The spec's Cartesian grid x 4..40 (shown from 0), y -20..20, z -20..10,
    /// with z shown up to 15 m (things above the grid are still in the FOV).
    pub fn paper() -> Self {
        Extent { x: (0.0, 40.0), y: (-20.0, 20.0), z: (-20.0, 15.0) }
    }
    fn bev_size(&self) -> (usize, usize) {
        (((self.y.1 - self.y.0) / RES) as usize, ((self.x.1 - self.x.0) / RES) as usize)
    }
    fn side_size(&self) -> (usize, usize) {
        (((self.x.1 - self.x.0) / RES) as usize, ((self.z.1 - self.z.0) / RES) as usize)
    }
    /// Bird's-eye pixel of a point: x up, y to the left.
    fn bev(&self, p: [f32; 3]) -> (i64, i64) {
        (((self.y.1 - p[1] as f64) / RES).floor() as i64, ((self.x.1 - p[0] as f64) / RES).floor() as i64)
    }
    /// Side pixel of a point: x to the right, z up.
    fn side(&self, p: [f32; 3]) -> (i64, i64) {
        (((p[0] as f64 - self.x.0) / RES).floor() as i64, ((self.z.1 - p[2] as f64) / RES).floor() as i64)
    }
}

fn dim(c: [u8; 3], f: f64) -> [u8; 3] {
    c.map(|v| (v as f64 * f) as u8)
}

fn fov_outline(bev: &mut Canvas, side: &mut Canvas, ext: &Extent, sensor: &SensorGeometry) {
    let to_bev = |x: f64, y: f64| ext.bev([x as f32, y as f32, 0.0]);
    let to_side = |x: f64, z: f64| ext.side([x as f32, 0.0, z as f32]);
    let (r0, r1) = (sensor.range.min_m as f64, sensor.range.max_m as f64);
    for deg in [sensor.azimuth.min_deg, sensor.azimuth.max_deg] {
        let a = (deg as f64).to_radians();
        bev.line(to_bev(r0 * a.cos(), r0 * a.sin()), to_bev(r1 * a.cos(), r1 * a.sin()), GRID);
    }
    for deg in [sensor.elevation.min_deg, sensor.elevation.max_deg] {
        let e = (deg as f64).to_radians();
        side.line(to_side(r0 * e.cos(), r0 * e.sin()), to_side(r1 * e.cos(), r1 * e.sin()), GRID);
    }
    // Top of the Cartesian grid (z = 10 m): points above it fall outside the RCC.
    for k in 0..side.w as i64 / 2 {
        let (_, z) = to_side(0.0, 10.0);
        side.set(2 * k, z, GRID);
    }
    for r in [r0, r1] {
        for k in 0..400 {
            let t = k as f64 / 399.0;
            let a = ((sensor.azimuth.min_deg + (sensor.azimuth.max_deg - sensor.azimuth.min_deg) * t as f32) as f64)
                .to_radians();
            let (x, y) = to_bev(r * a.cos(), r * a.sin());
            bev.set(x, y, GRID);
            let e = ((sensor.elevation.min_deg + (sensor.elevation.max_deg - sensor.elevation.min_deg) * t as f32)
                as f64)
                .to_radians();
            let (x, z) = to_side(r * e.cos(), r * e.sin());
            side.set(x, z, GRID);
        }
    }
}

/// Draws labelled points (class order so thin classes end on top).
fn draw_points(bev: &mut Canvas, side: &mut Canvas, ext: &Extent, xyz: &[[f32; 3]], label: &[u8], fade: f64) {
    for class in 1..=4u8 {
        let c = dim(CLASS_COLOURS[class as usize], fade);
        let size = if class >= 3 { 3 } else { 2 };
        for (p, _) in xyz.iter().zip(label).filter(|(_, &l)| l == class) {
            let (x, y) = ext.bev(*p);
            bev.dot(x, y, size, c);
            let (x, z) = ext.side(*p);
            side.dot(x, z, size, c);
        }
    }
}

/// Continuous bin coordinate of angle `th` (radians) on an axis.
fn angle_index(axis: &semradiff_runtime::radar::AngleAxis, th: f64) -> f64 {
    let (lo, hi) = ((axis.min_deg as f64).to_radians(), (axis.max_deg as f64).to_radians());
    let t = match axis.spacing {
        BinSpacing::UniformAngle => (th - lo) / (hi - lo),
        BinSpacing::UniformSine => (th.sin() - lo.sin()) / (hi.sin() - lo.sin()),
    };
    t * axis.bins as f64
}

/// Cube max projections onto the bird's-eye (max over elevation bins) and
/// side (max over azimuth bins) Cartesian panels, in dB above `noise`.
fn cube_views(cube: &[f32], sensor: &SensorGeometry, ext: &Extent, noise: f64, max_db: f64) -> (Canvas, Canvas) {
    let [nr, ne, na] = sensor.shape();
    let (bw, bh) = ext.bev_size();
    let (sw, sh) = ext.side_size();
    let mut bev = Canvas::new(bw, bh, colormap(0.0));
    let mut side = Canvas::new(sw, sh, colormap(0.0));
    let r_idx = |r: f64| (r - sensor.range.min_m as f64) / (sensor.range.max_m - sensor.range.min_m) as f64 * nr as f64;
    let el: Vec<f64> = (0..ne).map(|e| sensor.elevation.centre_rad(e)).collect();
    let az: Vec<f64> = (0..na).map(|a| sensor.azimuth.centre_rad(a)).collect();
    let db = |v: f32| 10.0 * (v as f64 / noise).max(1e-6).log10();
    for py in 0..bh {
        for px in 0..bw {
            let x = ext.x.1 - (py as f64 + 0.5) * RES;
            let y = ext.y.1 - (px as f64 + 0.5) * RES;
            let ai = angle_index(&sensor.azimuth, y.atan2(x));
            if x <= 0.0 || ai < 0.0 || ai >= na as f64 {
                continue;
            }
            let rho = x.hypot(y);
            let mut best = 0f32;
            for (e, &th) in el.iter().enumerate() {
                let z = rho * th.tan();
                if z < ext.z.0 || z > ext.z.1 {
                    continue;
                }
                let ri = r_idx(rho / th.cos());
                if ri >= 0.0 && ri < nr as f64 {
                    best = best.max(cube[(ri as usize * ne + e) * na + ai as usize]);
                }
            }
            if best > 0.0 {
                bev.px[py * bw + px] = colormap(db(best) / max_db);
            }
        }
    }
    for pz in 0..sh {
        for px in 0..sw {
            let x = ext.x.0 + (px as f64 + 0.5) * RES;
            let z = ext.z.1 - (pz as f64 + 0.5) * RES;
            if x <= 0.0 {
                continue;
            }
            let mut best = 0f32;
            for (a, &th) in az.iter().enumerate() {
                let y = x * th.tan();
                if y < ext.y.0 || y > ext.y.1 {
                    continue;
                }
                let rho = x / th.cos();
                let ei = angle_index(&sensor.elevation, z.atan2(rho));
                let ri = r_idx(rho.hypot(z));
                if ei >= 0.0 && ei < ne as f64 && ri >= 0.0 && ri < nr as f64 {
                    best = best.max(cube[(ri as usize * ne + ei as usize) * na + a]);
                }
            }
            if best > 0.0 {
                side.px[pz * sw + px] = colormap(db(best) / max_db);
            }
        }
    }
    (bev, side)
}

/// Native range x azimuth (max over elevation) and range x elevation (max over
/// azimuth) maps, range upwards, scaled to about `target` pixels.
fn native_views(
    cube: &[f32],
    sensor: &SensorGeometry,
    noise: f64,
    max_db: f64,
    target: (usize, usize),
) -> (Canvas, Canvas) {
    let [nr, ne, na] = sensor.shape();
    let mut ra = vec![0f32; nr * na];
    let mut re = vec![0f32; nr * ne];
    for r in 0..nr {
        for e in 0..ne {
            for a in 0..na {
                let v = cube[(r * ne + e) * na + a];
                ra[r * na + a] = ra[r * na + a].max(v);
                re[r * ne + e] = re[r * ne + e].max(v);
            }
        }
    }
    let db = |v: f32| 10.0 * (v as f64 / noise).max(1e-6).log10();
    let paint = |map: &[f32], cols: usize| {
        let sx = (target.0 / cols).max(1);
        let sy = (target.1 / nr).max(1);
        let mut c = Canvas::new(cols * sx, nr * sy, BG);
        for r in 0..nr {
            for k in 0..cols {
                // Left of the image = positive angle (left / up), range grows upwards.
                let colour = colormap(db(map[r * cols + (cols - 1 - k)]) / max_db);
                for y in 0..sy {
                    for x in 0..sx {
                        c.px[((nr - 1 - r) * sy + y) * c.w + k * sx + x] = colour;
                    }
                }
            }
        }
        c
    };
    (paint(&ra, na), paint(&re, ne))
}

/// Everything one composite needs besides the frame.
#[derive(Clone, Debug)]
pub struct RenderInfo {
    /// Header line.
    pub title: String,
    /// Sensor geometry.
    pub sensor: SensorGeometry,
    /// Mean noise power of the cube.
    pub noise_power: f64,
    /// Optional extra scores to print under the CFAR panels.
    pub cfar_note: String,
}

/// The composite image of one frame: rows GT / cube / CFAR (bird's-eye left,
/// side right) and the native range-azimuth / range-elevation maps.
pub fn render_frame(frame: &FrameData, info: &RenderInfo) -> Canvas {
    let ext = Extent::paper();
    let (bw, bh) = ext.bev_size();
    let (sw, sh) = ext.side_size();
    let margin = 10usize;
    let title_h = 18usize;
    let max_db = {
        let m = frame.cube.iter().fold(0f32, |m, &v| m.max(v)) as f64 / info.noise_power;
        (10.0 * m.max(10.0).log10() / 10.0).ceil() * 10.0
    };
    let mut panels: Vec<(String, Canvas, String, Canvas)> = Vec::new();
    // GT.
    let (mut gb, mut gs) = (Canvas::new(bw, bh, BG), Canvas::new(sw, sh, BG));
    fov_outline(&mut gb, &mut gs, &ext, &info.sensor);
    draw_points(&mut gb, &mut gs, &ext, &frame.lidar_xyz, &frame.lidar_label, 1.0);
    let counts: Vec<usize> = (1..=4u8).map(|c| frame.lidar_label.iter().filter(|&&l| l == c).count()).collect();
    panels.push((
        format!("GT BIRD'S-EYE (X UP, Y LEFT) N={}", frame.lidar_label.len()),
        gb,
        format!("GT SIDE (X RIGHT, Z UP) G{} T{} P{} W{}", counts[0], counts[1], counts[2], counts[3]),
        gs,
    ));
    // Cube.
    let (mut cb, mut cs) = cube_views(&frame.cube, &info.sensor, &ext, info.noise_power, max_db);
    fov_outline(&mut cb, &mut cs, &ext, &info.sensor);
    panels.push((
        format!("CUBE MAX OVER ELEVATION, 0..{max_db:.0} DB RE NOISE"),
        cb,
        format!("CUBE MAX OVER AZIMUTH, 0..{max_db:.0} DB"),
        cs,
    ));
    // CFAR.
    let (mut fb, mut fs) = (Canvas::new(bw, bh, BG), Canvas::new(sw, sh, BG));
    fov_outline(&mut fb, &mut fs, &ext, &info.sensor);
    draw_points(&mut fb, &mut fs, &ext, &frame.lidar_xyz, &frame.lidar_label, 0.35);
    let det = detection_points(&info.sensor, &frame.cfar_flat);
    for p in &det {
        let (x, y) = ext.bev(*p);
        fb.dot(x, y, 3, CFAR);
        let (x, z) = ext.side(*p);
        fs.dot(x, z, 3, CFAR);
    }
    panels.push((format!("CFAR (YELLOW) D={} OVER DIMMED GT", det.len()), fb, info.cfar_note.clone(), fs));
    // Native maps.
    let (ra, re) = native_views(&frame.cube, &info.sensor, info.noise_power, max_db, (bw, bh));
    panels.push(("RANGE (UP) X AZIMUTH (LEFT = +)".into(), ra, "RANGE (UP) X ELEVATION (LEFT = UP)".into(), re));

    let col_w = bw.max(sw).max(panels.iter().map(|p| p.1.w.max(p.3.w)).max().unwrap_or(0));
    let width = 3 * margin + 2 * col_w;
    let header = 40usize;
    let height = header + panels.iter().map(|p| title_h + p.1.h.max(p.3.h) + margin).sum::<usize>() + margin;
    let mut img = Canvas::new(width, height, [0, 0, 0]);
    img.text(margin as i64, 8, &info.title, TEXT, 2);
    let mut lx = margin as i64;
    let ly = 28;
    for (c, name) in [(1usize, "GROUND"), (2, "TREE"), (3, "POLE"), (4, "WIRE")] {
        img.dot(lx + 3, ly + 3, 7, CLASS_COLOURS[c]);
        lx += 12;
        lx += img.text(lx, ly, name, TEXT, 1) + 12;
    }
    img.dot(lx + 3, ly + 3, 7, CFAR);
    lx += 12;
    img.text(lx, ly, "CFAR", TEXT, 1);
    let mut y = header;
    for (t1, p1, t2, p2) in &panels {
        img.text(margin as i64, y as i64 + 4, t1, TEXT, 1);
        img.text((2 * margin + col_w) as i64, y as i64 + 4, t2, TEXT, 1);
        img.blit(p1, margin, y + title_h);
        img.blit(p2, 2 * margin + col_w, y + title_h);
        y += title_h + p1.h.max(p2.h) + margin;
    }
    img
}

/// The demo's composite: ground truth, CFAR and a prediction side by side
/// (bird's-eye row, side-view row), class colours, counts in the titles.
pub fn render_comparison(
    frame: &FrameData,
    prediction: (&[[f32; 3]], &[u8]),
    sensor: &SensorGeometry,
    title: &str,
    prediction_name: &str,
) -> Canvas {
    let ext = Extent::paper();
    let (bw, bh) = ext.bev_size();
    let (sw, sh) = ext.side_size();
    let (margin, title_h, header) = (10usize, 18usize, 40usize);
    let mut columns: Vec<(String, Canvas, Canvas)> = Vec::new();
    let panel = || {
        let (mut b, mut s) = (Canvas::new(bw, bh, BG), Canvas::new(sw, sh, BG));
        fov_outline(&mut b, &mut s, &ext, sensor);
        (b, s)
    };
    let (mut gb, mut gs) = panel();
    draw_points(&mut gb, &mut gs, &ext, &frame.lidar_xyz, &frame.lidar_label, 1.0);
    columns.push((format!("LIDAR GT N={}", frame.lidar_xyz.len()), gb, gs));
    let (mut fb, mut fs) = panel();
    draw_points(&mut fb, &mut fs, &ext, &frame.lidar_xyz, &frame.lidar_label, 0.25);
    let det = detection_points(sensor, &frame.cfar_flat);
    for p in &det {
        let (x, y) = ext.bev(*p);
        fb.dot(x, y, 3, CFAR);
        let (x, z) = ext.side(*p);
        fs.dot(x, z, 3, CFAR);
    }
    columns.push((format!("CFAR N={} (OVER DIMMED GT)", det.len()), fb, fs));
    let (mut pb, mut ps) = panel();
    draw_points(&mut pb, &mut ps, &ext, prediction.0, prediction.1, 1.0);
    columns.push((format!("{} N={}", prediction_name.to_uppercase(), prediction.0.len()), pb, ps));
    let col_w = bw.max(sw);
    let width = margin + columns.len() * (col_w + margin);
    let height = header + 2 * (title_h + margin) + bh + sh + margin;
    let mut img = Canvas::new(width, height, [0, 0, 0]);
    img.text(margin as i64, 8, title, TEXT, 2);
    let mut lx = margin as i64;
    for (c, name) in [(1usize, "GROUND"), (2, "TREE"), (3, "POLE"), (4, "WIRE")] {
        img.dot(lx + 3, 31, 7, CLASS_COLOURS[c]);
        lx += 12;
        lx += img.text(lx, 28, name, TEXT, 1) + 12;
    }
    img.dot(lx + 3, 31, 7, CFAR);
    img.text(lx + 12, 28, "CFAR", TEXT, 1);
    for (i, (name, b, s)) in columns.iter().enumerate() {
        let x = margin + i * (col_w + margin);
        img.text(x as i64, header as i64 + 4, &format!("{name} BIRD'S-EYE"), TEXT, 1);
        img.blit(b, x, header + title_h);
        let y = header + title_h + bh + margin;
        img.text(x as i64, y as i64 + 4, "SIDE (X RIGHT, Z UP)", TEXT, 1);
        img.blit(s, x, y + title_h);
    }
    img
}
