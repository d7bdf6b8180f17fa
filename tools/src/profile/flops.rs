//! FLOP counts of one PTv3 forward and of the Sem-RaDiff stages, from the
//! voxels per level: the count the `backbone` bench and `semradiff profile`
//! both use (dense FLOPs as PyTorch's counter sees them, 2 per
//! multiply-add; sparse convolutions counted from their real neighbour
//! pairs; int8 and f16 runs count the same operations as f32).

use semradiff_runtime::ptv3::{Op, Ptv3Config};
use std::collections::HashSet;

/// FLOPs per operation class ([`Op`] as index) of one backbone forward.
pub type OpFlops = [f64; 8];

/// Neighbour pairs of a voxel set for a `k x k x k` kernel (the centre
/// included): the multiply-adds per channel pair of a submanifold
/// convolution on `coords`.
pub fn pairs(coords: &[[u32; 3]], k: u32) -> u64 {
    let set: HashSet<[i64; 3]> = coords.iter().map(|c| c.map(i64::from)).collect();
    let h = i64::from(k / 2);
    let mut n = 0u64;
    for c in &set {
        for dx in -h..=h {
            for dy in -h..=h {
                for dz in -h..=h {
                    n += set.contains(&[c[0] + dx, c[1] + dy, c[2] + dz]) as u64;
                }
            }
        }
    }
    n
}

/// FLOPs per operation class of one forward of `cfg`, given the voxel
/// coordinates of every encoder level (`level_coords[s]`: level `s`,
/// `cfg.stages()` entries; level 0 = the input voxels). Structure work
/// (codes, sorts, maps) counts 0.
pub fn backbone_flops(cfg: &Ptv3Config, level_coords: &[Vec<[u32; 3]>]) -> OpFlops {
    let mut f = [0.0f64; 8];
    if level_coords.len() < cfg.stages() || cfg.stages() == 0 {
        return f;
    }
    let n: Vec<f64> = level_coords.iter().map(|c| c.len() as f64).collect();
    let p3: Vec<f64> = level_coords.iter().map(|c| pairs(c, 3) as f64).collect();
    f[Op::Embedding as usize] =
        2.0 * pairs(&level_coords[0], 5) as f64 * (cfg.in_channels * cfg.enc_channels[0]) as f64;
    let block = |f: &mut OpFlops, s: usize, c: usize, p: usize, blocks: usize| {
        let (c, nb) = (c as f64, blocks as f64);
        let pe = (p as f64).min(n[s]);
        f[Op::Conv as usize] += nb * 2.0 * p3[s] * c * c;
        f[Op::CpeLinear as usize] += nb * 2.0 * n[s] * c * c;
        f[Op::Attention as usize] += nb * (2.0 * n[s] * c * 4.0 * c + 4.0 * n[s] * pe * c);
        f[Op::Mlp as usize] += nb * 2.0 * n[s] * 2.0 * c * cfg.hidden(c as usize) as f64;
    };
    for s in 0..cfg.stages() {
        block(&mut f, s, cfg.enc_channels[s], cfg.enc_patch_size[s], cfg.enc_depths[s]);
        if s > 0 {
            f[Op::Pooling as usize] += 2.0 * n[s - 1] * (cfg.enc_channels[s - 1] * cfg.enc_channels[s]) as f64;
        }
    }
    for s in 0..cfg.stages().saturating_sub(1).min(cfg.dec_channels.len()) {
        let d = cfg.dec_channels[s];
        block(&mut f, s, d, cfg.dec_patch_size[s], cfg.dec_depths[s]);
        f[Op::Unpooling as usize] +=
            2.0 * (n[s + 1] * (cfg.dec_in_channels(s) * d) as f64 + n[s] * (cfg.enc_channels[s] * d) as f64);
    }
    f
}

/// FLOPs of Stage I on its M voxels: the backbone plus the structure and
/// semantic heads (k3 submanifold convolutions with 1 + `classes` outputs).
pub fn stage1_flops(cfg: &Ptv3Config, classes: usize, level_coords: &[Vec<[u32; 3]>]) -> f64 {
    let Some(level0) = level_coords.first() else { return 0.0 };
    let heads = 2.0 * pairs(level0, 3) as f64 * (cfg.out_channels() * (1 + classes)) as f64;
    backbone_flops(cfg, level_coords).iter().sum::<f64>() + heads
}

/// FLOPs of one Stage II network evaluation on its L voxels: the backbone,
/// the output head (k3, `classes` outputs) and the sigma-embedding
/// projections of every block (`emb_channels` -> the block's channels, one
/// row each; the sigma MLP itself is a few thousand FLOPs and not counted).
pub fn stage2_eval_flops(cfg: &Ptv3Config, classes: usize, level_coords: &[Vec<[u32; 3]>]) -> f64 {
    let Some(level0) = level_coords.first() else { return 0.0 };
    let head = 2.0 * pairs(level0, 3) as f64 * (cfg.out_channels() * classes) as f64;
    let t = cfg.emb_channels as f64;
    let enc: f64 = cfg.enc_channels.iter().zip(&cfg.enc_depths).map(|(&c, &d)| (d * c) as f64).sum();
    let dec: f64 = cfg.dec_channels.iter().zip(&cfg.dec_depths).map(|(&c, &d)| (d * c) as f64).sum();
    backbone_flops(cfg, level_coords).iter().sum::<f64>() + head + 2.0 * t * (enc + dec)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(n: u32) -> Vec<[u32; 3]> {
        let mut v = Vec::new();
        for x in 0..n {
            for y in 0..n {
                for z in 0..n {
                    v.push([x, y, z]);
                }
            }
        }
        v
    }

    /// `tiny`'s first encoder stage alone (no pooling, no decoder).
    fn one_level() -> Ptv3Config {
        let mut c = Ptv3Config::tiny();
        c.enc_depths.truncate(1);
        c.enc_channels.truncate(1);
        c.enc_num_head.truncate(1);
        c.enc_patch_size.truncate(1);
        c.stride.clear();
        c.dec_depths.clear();
        c.dec_channels.clear();
        c.dec_num_head.clear();
        c.dec_patch_size.clear();
        c
    }

    #[test]
    fn pairs_of_a_full_cube_are_the_per_axis_count_cubed() {
        // Per axis, n cells have n + 2 (n - 1) = 3n - 2 neighbour pairs
        // within distance 1 (k = 3), n + 2 (n - 1) + 2 (n - 2) = 5n - 6
        // within distance 2 (k = 5).
        for n in [1u32, 2, 3, 5] {
            let c = cube(n);
            assert_eq!(pairs(&c, 3), u64::from(3 * n - 2).pow(3), "n = {n}");
            if n >= 2 {
                assert_eq!(pairs(&c, 5), u64::from(5 * n - 6).pow(3), "n = {n}");
            }
        }
        // Duplicates count once; isolated voxels only pair with themselves.
        assert_eq!(pairs(&[[0, 0, 0], [0, 0, 0], [9, 9, 9]], 3), 2);
    }

    #[test]
    fn backbone_flops_match_the_layer_formulas_on_a_one_level_network() {
        let cfg = one_level();
        let c = cube(4);
        let f = backbone_flops(&cfg, std::slice::from_ref(&c));
        let (n, p3, p5) = (64.0, 1000.0, (5.0f64 * 4.0 - 6.0).powi(3));
        let ch = cfg.enc_channels[0] as f64;
        let blocks = cfg.enc_depths[0] as f64;
        let patch = (cfg.enc_patch_size[0] as f64).min(n);
        assert_eq!(f[Op::Embedding as usize], 2.0 * p5 * cfg.in_channels as f64 * ch);
        assert_eq!(f[Op::Conv as usize], blocks * 2.0 * p3 * ch * ch);
        assert_eq!(f[Op::CpeLinear as usize], blocks * 2.0 * n * ch * ch);
        assert_eq!(f[Op::Attention as usize], blocks * (8.0 * n * ch * ch + 4.0 * n * patch * ch));
        assert_eq!(f[Op::Mlp as usize], blocks * 4.0 * n * ch * cfg.hidden(ch as usize) as f64);
        assert_eq!(f[Op::Pooling as usize] + f[Op::Unpooling as usize] + f[Op::Structure as usize], 0.0);
        // Too few levels: nothing is counted rather than a panic.
        assert_eq!(backbone_flops(&Ptv3Config::tiny(), &[c]), [0.0; 8]);
    }

    #[test]
    fn stage_flops_add_the_heads() {
        let cfg = one_level();
        let c = vec![cube(3)];
        let body: f64 = backbone_flops(&cfg, &c).iter().sum();
        let c0 = cfg.out_channels() as f64;
        assert_eq!(stage1_flops(&cfg, 5, &c), body + 2.0 * 343.0 * c0 * 6.0);
        assert!(stage2_eval_flops(&cfg, 5, &c) >= body + 2.0 * 343.0 * c0 * 5.0);
        assert_eq!(stage1_flops(&cfg, 5, &[]), 0.0);
    }
}
