"""Training-capable Sem-RaDiff: the modules of `model.py` / `ptv3.py` with
gradients and train-mode BatchNorm, the losses of semradiff.md ("Training
targets", "Stage II") and the training-sample reader.

The model is `model.SemRaDiff` itself (so its state_dict keys are exactly
docs/model-format.md's, and a checkpoint loads into `model.build` and the
Rust runtime unchanged); only two things differ from the eval-mode
reference:

- every `ptv3.BatchNorm1d` is replaced by `TrainBatchNorm1d` (same
  parameters and buffers: weight, bias, running_mean, running_var, eps 1e-3),
  which uses batch statistics and updates the running statistics in train
  mode and is the reference's `F.batch_norm(training=False)` in eval mode;
- the forward passes below (`stage1_forward`, `stage2_forward`) are the
  reference's `PointTransformerV3.forward` / `Stage1.forward` /
  `Stage2.forward` without `torch.no_grad`, on a per-sample cached
  `Geometry` (serialization, pooled levels, clusters and neighbour maps only
  depend on the voxel coordinates, which are fixed per training sample).

The blocks, attention, sparse convolutions, pooling / unpooling and heads
are the reference modules, unchanged.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import model as srd
from . import ptv3
from . import serialization as ser
from .eval_points import read_safetensors

CLASSES = srd.CLASSES


# ----------------------------------------------------------------------------
# Train-mode BatchNorm with the reference's keys
# ----------------------------------------------------------------------------


class TrainBatchNorm1d(ptv3.BatchNorm1d):
    """`ptv3.BatchNorm1d` (keys weight, bias, running_mean, running_var,
    eps 1e-3) that normalises with batch statistics in train mode and updates
    the running statistics (`momentum`, PyTorch convention: new = (1 - m) old
    + m batch, unbiased variance). `momentum=None` = cumulative average (used
    to re-estimate the statistics). Eval mode is the reference exactly."""

    def __init__(self, c: int, eps: float = ptv3.BN_EPS, momentum: float | None = 0.1):
        super().__init__(c, eps)
        self.momentum = momentum
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long), persistent=False)

    def forward(self, x):
        if self.training and x.shape[0] > 1:
            self.num_batches_tracked += 1
            m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                training=True, momentum=m, eps=self.eps)
        return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                            training=False, momentum=0.0, eps=self.eps)


def _swap_batchnorm(module: nn.Module, momentum: float) -> int:
    n = 0
    for name, child in list(module.named_children()):
        if isinstance(child, ptv3.BatchNorm1d) and not isinstance(child, TrainBatchNorm1d):
            bn = TrainBatchNorm1d(child.weight.shape[0], child.eps, momentum)
            bn.load_state_dict(child.state_dict())
            setattr(module, name, bn)
            n += 1
        else:
            n += _swap_batchnorm(child, momentum)
    return n


def build_trainable(cfg: dict, state_dict: dict | None = None, bn_momentum: float = 0.1) -> srd.SemRaDiff:
    """`model.SemRaDiff(cfg)` with train-mode BatchNorm; `state_dict` (full
    keys) loaded strictly when given. Train mode."""
    m = srd.SemRaDiff(cfg)
    _swap_batchnorm(m, bn_momentum)
    if state_dict is not None:
        sd = {k: v for k, v in state_dict.items() if not k.endswith(".num_batches_tracked")}
        m.load_state_dict(sd, strict=True)
    return m.train()


def set_bn_momentum(module: nn.Module, momentum: float | None, reset: bool = False):
    for mod in module.modules():
        if isinstance(mod, TrainBatchNorm1d):
            mod.momentum = momentum
            if reset:
                mod.running_mean.zero_()
                mod.running_var.fill_(1.0)
                mod.num_batches_tracked.zero_()


def export_state_dict(m: nn.Module) -> dict:
    """Contiguous f32 copies of the state_dict (docs/model-format.md keys)."""
    return {k: v.detach().to(torch.float32).contiguous().clone() for k, v in m.state_dict().items()
            if not k.endswith("num_batches_tracked")}


# ----------------------------------------------------------------------------
# Cached geometry and the forward passes
# ----------------------------------------------------------------------------


@dataclass
class Geometry:
    """Levels 0..S-1 of a voxel set and the clusters mapping level s-1 rows
    to level s rows (what `SerializedPooling.forward` computes)."""
    levels: list
    clusters: list  # clusters[s - 1]: [N_{s-1}] int64 into level s


def make_geometry(grid_coord: torch.Tensor, backbone: ptv3.PointTransformerV3) -> Geometry:
    cfg = backbone.cfg
    level = ptv3.make_level(grid_coord.to(torch.int64), backbone.orders)
    levels, clusters = [level], []
    for s in range(1, backbone.num_stages):
        stride = cfg["stride"][s - 1]
        p = (stride - 1).bit_length()
        if p > level.depth:
            p = 0
        codes = level.codes >> (3 * p)
        uniq, cluster = torch.unique(codes[0], sorted=True, return_inverse=True)
        m = uniq.numel()
        new_grid = torch.zeros(m, 3, dtype=torch.int64)
        new_grid[cluster] = level.grid_coord >> p
        new_codes = torch.zeros(codes.shape[0], m, dtype=torch.int64)
        new_codes[:, cluster] = codes
        order, inverse = ser.orders_from_codes(new_codes)
        level = ptv3.Level(new_grid, level.depth - p, new_codes, order, inverse, {})
        levels.append(level)
        clusters.append(cluster)
    return Geometry(levels, clusters)


def _pool(down: ptv3.SerializedPooling, x: torch.Tensor, cluster: torch.Tensor, m: int) -> torch.Tensor:
    h = down.proj(x)
    feat = torch.zeros(m, h.shape[1], dtype=h.dtype).scatter_reduce(
        0, cluster.unsqueeze(1).expand_as(h), h, reduce="amax", include_self=False)
    return F.gelu(down.norm[0](feat))


def backbone_forward(bb: ptv3.PointTransformerV3, geo: Geometry, feat: torch.Tensor,
                     emb: torch.Tensor | None = None) -> torch.Tensor:
    """`PointTransformerV3.forward` with gradients on a cached geometry:
    final features [N, dec_channels[0]] in input row order."""
    cfg = bb.cfg
    S = bb.num_stages
    level = geo.levels[0]
    x = bb.embedding(feat.to(torch.float32), level)
    skips = []
    for s in range(S):
        st = getattr(bb.enc, f"enc{s}")
        if s > 0:
            skips.append((x, level, geo.clusters[s - 1]))
            level = geo.levels[s]
            x = _pool(st.down, x, geo.clusters[s - 1], level.n)
        for i in range(cfg["enc_depths"][s]):
            x = getattr(st, f"block{i}")(x, level, None, emb)
    for s in reversed(range(S - 1)):
        st = getattr(bb.dec, f"dec{s}")
        skip_x, skip_level, cluster = skips.pop()
        x, skip_branch = st.up(x, skip_x, cluster, return_skip_branch=True)
        level = skip_level
        for i in range(cfg["dec_depths"][s]):
            conv_in = skip_branch if (i == 0 and bb.cpe_after_unpool == "skip") else None
            x = getattr(st, f"block{i}")(x, level, conv_in, emb)
    return x


def stage1_forward(st1: srd.Stage1, geo: Geometry, feat: torch.Tensor):
    """(struct logit [M] (before the sigmoid), sem logits [M, S])."""
    h = backbone_forward(st1.backbone, geo, feat)
    level = geo.levels[0]
    return st1.struct_head(h, level)[:, 0], st1.sem_head(h, level)


def sigma_embedding(st2: srd.Stage2, c_noise: float) -> torch.Tensor:
    """sigma_embed.mlp.2(SiLU(mlp.0(sinusoidal_E(c_noise)))), with gradients."""
    e = torch.from_numpy(srd.sinusoidal(np.float32(c_noise), st2.sigma_embed.dim))
    return st2.sigma_embed.mlp(e)


def stage2_forward(st2: srd.Stage2, geo: Geometry, x_in: torch.Tensor, cond: torch.Tensor,
                   c_noise: float) -> torch.Tensor:
    """F(x_in; c_noise, C) [L, S]."""
    emb = sigma_embedding(st2, c_noise)
    feat = torch.cat([x_in.to(torch.float32), cond.to(torch.float32)], 1)
    h = backbone_forward(st2.backbone, geo, feat, emb)
    return st2.out_head(h, geo.levels[0])


# ----------------------------------------------------------------------------
# Preconditioning (semradiff.md "Stage II"; float64 scalars for training)
# ----------------------------------------------------------------------------


def edm_scalings(s: float, sd: float):
    """(c_skip, c_out, c_in, c_noise) of the EDM denoiser."""
    d2 = s * s + sd * sd
    return sd * sd / d2, s * sd / math.sqrt(d2), 1.0 / math.sqrt(d2), math.log(s) / 4.0


def consistency_scalings(s: float, sd: float, smin: float):
    """(c_skip, c_out, c_in, c_noise) of the consistency function."""
    d2 = s * s + sd * sd
    sh = s - smin
    return sd * sd / (sh * sh + sd * sd), sd * sh / math.sqrt(d2), 1.0 / math.sqrt(d2), math.log(s) / 4.0


def denoise(st2: srd.Stage2, geo: Geometry, x: torch.Tensor, cond: torch.Tensor, sc) -> torch.Tensor:
    """c_skip x + c_out F(c_in x; c_noise, C)."""
    c_skip, c_out, c_in, c_noise = sc
    return c_skip * x + c_out * stage2_forward(st2, geo, c_in * x, cond, c_noise)


def karras_sigmas(n: int, smin: float, smax: float, rho: float) -> list:
    """n sigmas ascending from smin to smax (the consistency-models
    discretisation t_i = (smin^(1/rho) + (i-1)/(n-1) (smax^(1/rho) - smin^(1/rho)))^rho)."""
    a, b = smin ** (1.0 / rho), smax ** (1.0 / rho)
    return [(a + i / (n - 1) * (b - a)) ** rho for i in range(n)]


# ----------------------------------------------------------------------------
# Training samples (`semradiff dataset build`, docs/dataset.md)
# ----------------------------------------------------------------------------


@dataclass
class Sample:
    name: str
    grid_coord: torch.Tensor   # [M,3] int64
    feat: torch.Tensor         # [M,2] f32
    struct_target: torch.Tensor  # [M] f32
    sem_target: torch.Tensor   # [M] int64
    fine_label: torch.Tensor   # [M] int64
    geo: Geometry | None = None


def load_samples(dirs, frames_from: int = 0) -> list:
    """Every sample of the built directories (build.json order); frames
    before `frames_from` (ring not yet full) are skipped."""
    out = []
    for d in dirs:
        with open(os.path.join(d, "build.json")) as f:
            b = json.load(f)
        for i, name in enumerate(b["files"]):
            if i < frames_from:
                continue
            t, _ = read_safetensors(os.path.join(d, name))
            if len(t["voxel_index"]) == 0:
                continue
            out.append(Sample(
                name=f"{os.path.basename(os.path.normpath(d))}/{name}",
                grid_coord=torch.from_numpy(t["voxel_index"].astype(np.int64)),
                feat=torch.from_numpy(t["features"].astype(np.float32)),
                struct_target=torch.from_numpy(t["struct_target"].astype(np.float32)),
                sem_target=torch.from_numpy(t["sem_target"].astype(np.int64)),
                fine_label=torch.from_numpy(t["fine_label"].astype(np.int64)),
            ))
    return out


def class_weights(counts, power: float = 0.5, cap: float = 5.0) -> torch.Tensor:
    """w_c = min(cap, (n_max / n_c)^power) (1 for the most frequent class;
    classes never seen get the cap)."""
    c = np.asarray(counts, dtype=np.float64)
    w = np.where(c > 0, (c.max() / np.maximum(c, 1.0)) ** power, cap)
    return torch.tensor(np.minimum(w, cap), dtype=torch.float32)
