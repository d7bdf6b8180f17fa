#!/usr/bin/env python3
"""Sem-RaDiff trainer (CPU, PyTorch): Stage I, Stage II EDM teacher, Stage II
consistency distillation. See README.md ("Training") and models/README.md.

    python3 tools/reference/train.py stage1 --base INIT.safetensors --data B1 B2 ... --out RUN
    python3 tools/reference/train.py edm    --data B1 B2 ... --out RUN     # reads RUN/stage1.safetensors
    python3 tools/reference/train.py cd     --data B1 B2 ... --out RUN     # reads RUN/edm.safetensors
    python3 tools/reference/train.py all    --base INIT.safetensors --data ... --out RUN

`--data` are directories written by `semradiff dataset build` (one per
simulated sequence). `--base` is a model file of `semradiff init-model`:
its `semradiff.model` configuration (with the `preprocess` section replaced
by the one the samples were built with) and its generated weights are the
starting point (BatchNorm running statistics reset to 0 / 1).

Each phase writes, in `--out`:
  PHASE.safetensors   complete f32 model file (both stages, docs/model-format.md),
                      `__metadata__["semradiff.model"]` = the configuration JSON
  PHASE.state.pt      resume state (weights, optimiser, EMA, RNG, iteration)
  PHASE.log.csv       losses per logged iteration (iter, loss terms, lr, seconds)
  PHASE.json          summary (arguments, class weights, wall time, final losses)
`--resume` continues from PHASE.state.pt up to `--iters`. Everything is seeded
(`--seed`); one thread (`torch.set_num_threads(1)`, set by the package).

Objectives (semradiff.md "Training targets", "Stage II"):
  stage1  BCE(sigmoid(struct), struct_target) + class-weighted CE(sem, sem_target), Adam.
  edm     x = one-hot fine label at the L voxels Stage I keeps, C = [y_st, label/(S-1)]
          from the frozen Stage I; ln s ~ N(-1.2, 1.2^2) (one sigma per sample),
          loss lambda(s) w_c |D(x + s n; s, C) - x|^2, lambda = (s^2+sd^2)/(s sd)^2, RAdam.
  cd      consistency distillation from the EDM teacher: N-point Karras
          discretisation of [sigma_min, sigma_max], Heun step t_{n+1} -> t_n
          with the teacher, loss w_c |f(x_{t_{n+1}}, t_{n+1}) - f_ema(x^_{t_n}, t_n)|^2,
          EMA target network (mu), student initialised from the teacher, RAdam.
"""
from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from semradiff_ref import model as srd  # noqa: E402
from semradiff_ref import st_io  # noqa: E402
from semradiff_ref import train_model as tm  # noqa: E402
from semradiff_ref.eval_points import read_safetensors  # noqa: E402

S = srd.CLASSES


# ----------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------


def read_model_file(path: str):
    """(config dict, {key: tensor}) of a semradiff f32 safetensors model."""
    t, meta = read_safetensors(path)
    if "semradiff.model" not in meta:
        raise SystemExit(f"{path}: no `semradiff.model` metadata (not a semradiff model file)")
    cfg = json.loads(meta["semradiff.model"])
    sd = {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in t.items()}
    return cfg, sd


def write_model_file(path: str, cfg: dict, model: torch.nn.Module, info: dict):
    sd = tm.export_state_dict(model)
    meta = {"semradiff.model": json.dumps(cfg, sort_keys=True),
            "semradiff.tool": "tools/reference/train.py",
            "semradiff.train": json.dumps(info, sort_keys=True)}
    tmp = path + ".partial"
    st_io.save(sd, tmp, meta)
    os.replace(tmp, path)


def data_config(dirs) -> dict:
    """The `config` of every build.json (they must agree)."""
    cfgs = []
    for d in dirs:
        with open(os.path.join(d, "build.json")) as f:
            cfgs.append(json.load(f)["config"])
    for d, c in zip(dirs, cfgs):
        if c != cfgs[0]:
            raise SystemExit(f"{d}: built with another pre-processing configuration than {dirs[0]}")
    return cfgs[0]


def model_config(base_cfg: dict, dirs) -> dict:
    cfg = copy.deepcopy(base_cfg)
    pre = data_config(dirs)
    for k in ("sensor", "grid"):
        if pre[k] != cfg["preprocess"][k]:
            raise SystemExit(f"the samples' {k} differs from the base model's")
    cfg["preprocess"] = pre
    return cfg


class Log:
    def __init__(self, path: str, fields, resume: bool):
        self.fields = ["iter"] + list(fields) + ["lr", "seconds"]
        new = not (resume and os.path.exists(path))
        self.f = open(path, "w" if new else "a", newline="")
        self.w = csv.writer(self.f)
        if new:
            self.w.writerow(self.fields)

    def row(self, it, vals, lr, sec):
        self.w.writerow([it] + [f"{v:.6g}" for v in vals] + [f"{lr:.6g}", f"{sec:.1f}"])
        self.f.flush()


def lr_at(it: int, iters: int, lr: float, warmup: int) -> float:
    if it < warmup:
        return lr * (it + 1) / warmup
    p = (it - warmup) / max(1, iters - warmup)
    return lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * p)))


def epoch_order(rng: np.random.Generator, n: int, iters: int) -> np.ndarray:
    out = []
    while len(out) < iters:
        out.extend(rng.permutation(n).tolist())
    return np.array(out[:iters], dtype=np.int64)


def mirror_coords(grid_coord: torch.Tensor, dims_y: int) -> torch.Tensor:
    """Grid coordinates [M,3] mirrored in the radar's y axis (azimuth -> -azimuth):
    y -> dims_y - 1 - y. The tiny sensor and grid are symmetric in y, so a
    mirrored frame is another valid frame with the same features and labels."""
    g = grid_coord.clone()
    g[:, 1] = dims_y - 1 - g[:, 1]
    return g


def mirror_draws(seed: int, iters: int, on: bool) -> np.ndarray:
    """Per-iteration mirror flags (own stream, so runs without --mirror are unchanged)."""
    if not on:
        return np.zeros(iters, dtype=bool)
    return np.random.default_rng(seed + 3000).random(iters) < 0.5


def pooled_iou(pred: torch.Tensor, target: torch.Tensor) -> tuple:
    """Per-class IoU of voxel labels pooled over all given voxels (classes
    1..S-1; TP / (TP + FP + FN) of the label sets) and their mean; a class
    absent from both gets None and is left out of the mean."""
    ious = []
    for c in range(1, S):
        tp = int(((pred == c) & (target == c)).sum())
        fp = int(((pred == c) & (target != c)).sum())
        fn = int(((pred != c) & (target == c)).sum())
        ious.append(tp / (tp + fp + fn) if tp + fp + fn > 0 else None)
    d = [v for v in ious if v is not None]
    return ious, (sum(d) / len(d) if d else 0.0)


class ValLog:
    """Validation checks of one phase: PHASE.val.csv rows and the best weights
    (by voxel mIoU) kept in memory."""

    def __init__(self, path: str, resume: bool):
        new = not (resume and os.path.exists(path))
        self.f = open(path, "w" if new else "a", newline="")
        self.w = csv.writer(self.f)
        if new:
            self.w.writerow(["iter", "miou"] + [f"iou_{c}" for c in range(1, S)])
        self.best, self.best_iter, self.best_state = -1.0, 0, None

    def add(self, it, ious, miou, module):
        self.w.writerow([it, f"{miou:.5f}"] + ["" if v is None else f"{v:.5f}" for v in ious])
        self.f.flush()
        if miou > self.best:
            self.best, self.best_iter = miou, it
            self.best_state = copy.deepcopy(module.state_dict())


def save_state(path, it, model, opt, extra, t_used):
    state = {"iter": it, "model": model.state_dict(), "opt": opt.state_dict(), "extra": extra,
             "torch_rng": torch.get_rng_state(), "seconds": t_used}
    torch.save(state, path + ".partial")
    os.replace(path + ".partial", path)


# ----------------------------------------------------------------------------
# Stage I
# ----------------------------------------------------------------------------


def bn_recalibrate(module, fwd, items, n: int):
    """Re-estimates the BatchNorm running statistics of `module` as the
    cumulative average over `n` forward passes (no gradients, nothing else changes)."""
    tm.set_bn_momentum(module, None, reset=True)
    module.train()
    with torch.no_grad():
        for k in range(min(n, len(items))):
            fwd(items[k])
    tm.set_bn_momentum(module, 0.1)
    module.eval()


def sample_geometry(s, backbone, mirrored: bool, dims_y: int):
    """The cached geometry of a sample (Stage I `Sample` or `S2Sample`), or of
    its mirror image (`mirror_coords`), built on first use."""
    if not mirrored:
        if s.geo is None:
            s.geo = tm.make_geometry(s.grid_coord, backbone)
        return s.geo
    if getattr(s, "geo_m", None) is None:
        s.geo_m = tm.make_geometry(mirror_coords(s.grid_coord, dims_y), backbone)
    return s.geo_m


def load_val(a, cfg) -> list:
    """Validation samples (`--val`, frames with a full ring only), or []."""
    if not a.val:
        return []
    if data_config(a.val) != cfg["preprocess"]:
        raise SystemExit("--val was built with another pre-processing configuration than --data")
    return tm.load_samples(a.val, frames_from=int(cfg["preprocess"]["frames"]) - 1)


def val_extra(vlog) -> dict:
    if not vlog or vlog.best_state is None:
        return {}
    return {"val_best": vlog.best, "val_best_iter": vlog.best_iter, "val_best_state": vlog.best_state}


def restore_val_best(vlog, extra: dict):
    """The best validation weights saved in a resume state's `extra`."""
    if vlog and "val_best_state" in extra:
        vlog.best, vlog.best_iter = extra["val_best"], extra["val_best_iter"]
        vlog.best_state = extra["val_best_state"]


def val_info(vlog) -> dict:
    if not vlog:
        return {}
    return {"selected_iter": vlog.best_iter, "val_voxel_miou": round(vlog.best, 5)}


def stage1_val(st1, val) -> tuple:
    """Pooled voxel IoU of Stage I's label (argmax, ties low) against the
    semantic target, over the validation samples (eval mode)."""
    st1.eval()
    preds, tgts = [], []
    with torch.no_grad():
        for s in val:
            if s.geo is None:
                s.geo = tm.make_geometry(s.grid_coord, st1.backbone)
            _, sem = tm.stage1_forward(st1, s.geo, s.feat)
            preds.append(torch.from_numpy(srd.argmax_lower(sem.numpy())))
            tgts.append(s.sem_target)
    return pooled_iou(torch.cat(preds), torch.cat(tgts))


def run_stage1(a, base_cfg, base_sd):
    out = os.path.join(a.out, "stage1")
    cfg = model_config(base_cfg, a.data)
    samples = tm.load_samples(a.data)
    counts = np.bincount(torch.cat([s.sem_target for s in samples]).numpy(), minlength=S)
    w = tm.class_weights(counts, a.class_power, a.class_cap)
    print(f"stage1: {len(samples)} samples, mean M {np.mean([len(s.grid_coord) for s in samples]):.0f}, "
          f"semantic target counts {counts.tolist()}, class weights {[round(float(v), 3) for v in w]}")
    model = tm.build_trainable(cfg, base_sd)
    tm.set_bn_momentum(model, a.bn_momentum, reset=True)
    st1 = model.stage1
    opt = torch.optim.Adam(st1.parameters(), lr=a.lr)
    torch.manual_seed(a.seed)
    order = epoch_order(np.random.default_rng(a.seed), len(samples), a.iters)
    flips = mirror_draws(a.seed, a.iters, a.mirror)
    dims_y = int(cfg["preprocess"]["grid"]["dims"][1])
    val = load_val(a, cfg)
    vlog = ValLog(out + ".val.csv", a.resume) if val else None
    start, t_used = 0, 0.0
    if a.resume and os.path.exists(out + ".state.pt"):
        st = torch.load(out + ".state.pt", weights_only=False)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        torch.set_rng_state(st["torch_rng"])
        start, t_used = st["iter"], st["seconds"]
        restore_val_best(vlog, st["extra"])
        print(f"stage1: resumed at iteration {start}")
    log = Log(out + ".log.csv", ["loss", "bce", "ce"], a.resume)
    t0 = time.time()
    acc = np.zeros(3)
    nacc = 0
    st1.train()
    for it in range(start, a.iters):
        s = samples[order[it]]
        geo = sample_geometry(s, st1.backbone, bool(flips[it]), dims_y)
        lr = lr_at(it, a.iters, a.lr, a.warmup)
        for g in opt.param_groups:
            g["lr"] = lr
        st_logit, sem = tm.stage1_forward(st1, geo, s.feat)
        bce = F.binary_cross_entropy_with_logits(st_logit, s.struct_target)
        ce = F.cross_entropy(sem, s.sem_target, weight=w)
        loss = bce + ce
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(st1.parameters(), a.clip)
        opt.step()
        acc += [loss.item(), bce.item(), ce.item()]
        nacc += 1
        if (it + 1) % a.log_every == 0 or it + 1 == a.iters:
            sec = t_used + time.time() - t0
            log.row(it + 1, acc / nacc, lr, sec)
            print(f"stage1 {it + 1}/{a.iters}: loss {acc[0] / nacc:.4f} (bce {acc[1] / nacc:.4f}, "
                  f"ce {acc[2] / nacc:.4f}), lr {lr:.2e}, {sec:.0f} s", flush=True)
            acc[:] = 0
            nacc = 0
        if vlog and ((it + 1) % a.val_every == 0 or it + 1 == a.iters):
            ious, miou = stage1_val(st1, val)
            vlog.add(it + 1, ious, miou, st1)
            st1.train()
            print(f"stage1 {it + 1}: validation voxel mIoU {100 * miou:.2f} % "
                  f"(best {100 * vlog.best:.2f} at {vlog.best_iter})", flush=True)
        if (it + 1) % a.save_every == 0 and it + 1 < a.iters:
            save_state(out + ".state.pt", it + 1, model, opt, val_extra(vlog), t_used + time.time() - t0)
    if vlog:
        st1.load_state_dict(vlog.best_state)
        print(f"stage1: kept the weights of iteration {vlog.best_iter} (validation voxel mIoU "
              f"{100 * vlog.best:.2f} %)")
    if a.bn_recal:
        for s in samples:
            if s.geo is None:
                s.geo = tm.make_geometry(s.grid_coord, st1.backbone)
        rng = np.random.default_rng(a.seed + 1)
        items = [samples[i] for i in rng.permutation(len(samples))]
        bn_recalibrate(st1, lambda s: tm.stage1_forward(st1, s.geo, s.feat), items, a.bn_recal)
    wall = t_used + time.time() - t0
    save_state(out + ".state.pt", a.iters, model, opt, val_extra(vlog), wall)
    info = {"phase": "stage1", "iters": a.iters, "lr": a.lr, "seed": a.seed, "samples": len(samples),
            "class_weights": w.tolist(), "wall_seconds": round(wall, 1), "mirror": a.mirror,
            **val_info(vlog)}
    write_model_file(out + ".safetensors", cfg, model, info)
    with open(out + ".json", "w") as f:
        json.dump({**info, "data": a.data, "semantic_counts": counts.tolist()}, f, indent=2)
    print(f"stage1: wrote {out}.safetensors ({wall:.0f} s)")
    return cfg


# ----------------------------------------------------------------------------
# Stage II data: the frozen Stage I on every sample
# ----------------------------------------------------------------------------


class S2Sample:
    __slots__ = ("name", "grid_coord", "cond", "x", "w_idx", "geo", "geo_m")


def stage2_samples(model, samples) -> list:
    """Frozen Stage I (eval mode, docs/model-format.md semantics) on every
    sample: L voxels, condition C, one-hot fine label x."""
    st1 = model.stage1.eval()
    out = []
    with torch.no_grad():
        for s in samples:
            geo = tm.make_geometry(s.grid_coord, st1.backbone)
            st_logit, sem = tm.stage1_forward(st1, geo, s.feat)
            y = torch.sigmoid(st_logit)
            labels = torch.from_numpy(srd.argmax_lower(sem.numpy()))
            keep = torch.nonzero(labels != 0).flatten()
            if keep.numel() < 2:
                continue
            r = S2Sample()
            r.name = s.name
            r.grid_coord = s.grid_coord[keep]
            r.cond = torch.stack([y[keep], labels[keep].to(torch.float32) / float(S - 1)], 1)
            fine = s.fine_label[keep]
            r.x = F.one_hot(fine, S).to(torch.float32)
            r.w_idx = fine
            r.geo = r.geo_m = None
            out.append(r)
    return out


def weighted_mse(d, x, w):
    """sum_i w_i mean_c (d - x)^2 / sum_i w_i."""
    return (w * ((d - x) ** 2).mean(1)).sum() / w.sum()


def stage1_fingerprint(model, dirs) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model.stage1.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().to(torch.float32).contiguous().numpy().tobytes())
    for d in dirs:
        h.update(os.path.abspath(d).encode())
        with open(os.path.join(d, "build.json"), "rb") as f:
            h.update(f.read())
    return h.hexdigest()


def s2_setup(a, phase, init_name):
    init = os.path.join(a.out, init_name + ".safetensors")
    cfg, sd = read_model_file(init)
    model = tm.build_trainable(cfg, sd, a.bn_momentum)
    samples = tm.load_samples(a.data)
    # The frozen Stage I's outputs are cached in the run directory (they only
    # depend on the Stage I weights and the samples).
    cache = os.path.join(a.out, "stage2_inputs.pt")
    fp = stage1_fingerprint(model, a.data)
    s2 = None
    if os.path.exists(cache):
        c = torch.load(cache, weights_only=False)
        if c.get("fingerprint") == fp:
            s2 = []
            for name, g, cond, fine in c["samples"]:
                r = S2Sample()
                r.name, r.grid_coord, r.cond, r.w_idx, r.geo, r.geo_m = name, g, cond, fine, None, None
                r.x = F.one_hot(fine, S).to(torch.float32)
                s2.append(r)
            print(f"{phase}: Stage I outputs from {cache}")
    if s2 is None:
        s2 = stage2_samples(model, samples)
        torch.save({"fingerprint": fp, "samples": [(r.name, r.grid_coord, r.cond, r.w_idx) for r in s2]},
                   cache + ".partial")
        os.replace(cache + ".partial", cache)
    counts = np.bincount(torch.cat([s.w_idx for s in s2]).numpy(), minlength=S)
    w = tm.class_weights(counts, a.class_power, a.class_cap)
    print(f"{phase}: {len(s2)} samples, mean L {np.mean([len(s.grid_coord) for s in s2]):.0f} "
          f"(mean M {np.mean([len(s.grid_coord) for s in samples]):.0f}), fine label counts at L "
          f"{counts.tolist()}, class weights {[round(float(v), 3) for v in w]}", flush=True)
    val = stage2_samples(model, load_val(a, cfg)) if a.val else []
    return cfg, model, s2, counts, w, val


def stage2_val(st2, val, scalings) -> tuple:
    """Pooled voxel IoU of the one-step label (argmax of D(sigma_max z; sigma_max),
    ties low, 0 = free) against the fine label at the validation samples' L
    voxels; `scalings(sigma)` is the preconditioning. Fixed noise (seed 0)."""
    st2.eval()
    g = torch.Generator().manual_seed(0)
    preds, tgts = [], []
    with torch.no_grad():
        for s in val:
            if s.geo is None:
                s.geo = tm.make_geometry(s.grid_coord, st2.backbone)
            smax = scalings.sigma_max
            z = torch.randn(s.x.shape, generator=g)
            d = tm.denoise(st2, s.geo, smax * z, s.cond, scalings(smax))
            preds.append(torch.from_numpy(srd.argmax_lower(d.numpy())))
            tgts.append(s.w_idx)
    return pooled_iou(torch.cat(preds), torch.cat(tgts))


class Scalings:
    """A preconditioning as a callable of sigma, with the sigma validation starts from."""

    def __init__(self, fn, sigma_max: float):
        self.fn, self.sigma_max = fn, sigma_max

    def __call__(self, sigma):
        return self.fn(sigma)


def run_edm(a):
    out = os.path.join(a.out, "edm")
    cfg, model, s2, counts, w, val = s2_setup(a, "edm", "stage1")
    sig = cfg["sigma"]
    sd, smin, smax = float(sig["sigma_data"]), float(sig["sigma_min"]), float(sig["sigma_max"])
    st2 = model.stage2
    # Stage II starts from the generated weights: its BatchNorm statistics are reset.
    tm.set_bn_momentum(st2, a.bn_momentum, reset=True)
    opt = torch.optim.RAdam(st2.parameters(), lr=a.lr)
    torch.manual_seed(a.seed)
    order = epoch_order(np.random.default_rng(a.seed), len(s2), a.iters)
    # Separate streams, so a shorter run is a prefix of a longer one.
    ln_sigma = np.random.default_rng(a.seed + 1000).normal(a.p_mean, a.p_std, size=a.iters)
    flips = mirror_draws(a.seed, a.iters, a.mirror)
    dims_y = int(cfg["preprocess"]["grid"]["dims"][1])
    vlog = ValLog(out + ".val.csv", a.resume) if val else None
    vscale = Scalings(lambda sg: tm.edm_scalings(sg, sd), smax)
    start, t_used = 0, 0.0
    if a.resume and os.path.exists(out + ".state.pt"):
        st = torch.load(out + ".state.pt", weights_only=False)
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["opt"])
        torch.set_rng_state(st["torch_rng"])
        start, t_used = st["iter"], st["seconds"]
        restore_val_best(vlog, st["extra"])
        print(f"edm: resumed at iteration {start}")
    log = Log(out + ".log.csv", ["loss", "loss_lo", "loss_hi"], a.resume)
    t0 = time.time()
    acc, nacc = np.zeros(3), np.zeros(3)
    st2.train()
    model.stage1.eval()
    for it in range(start, a.iters):
        s = s2[order[it]]
        geo = sample_geometry(s, st2.backbone, bool(flips[it]), dims_y)
        lr = lr_at(it, a.iters, a.lr, a.warmup)
        for g in opt.param_groups:
            g["lr"] = lr
        sigma = float(np.clip(math.exp(ln_sigma[it]), smin, smax))
        n = torch.randn_like(s.x)
        d = tm.denoise(st2, geo, s.x + sigma * n, s.cond, tm.edm_scalings(sigma, sd))
        lam = (sigma * sigma + sd * sd) / (sigma * sd) ** 2
        loss = lam * weighted_mse(d, s.x, w[s.w_idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(st2.parameters(), a.clip)
        opt.step()
        v = loss.item()
        acc[0] += v
        nacc[0] += 1
        k = 1 if sigma < 0.5 else 2
        acc[k] += v
        nacc[k] += 1
        if (it + 1) % a.log_every == 0 or it + 1 == a.iters:
            sec = t_used + time.time() - t0
            vals = acc / np.maximum(nacc, 1)
            log.row(it + 1, vals, lr, sec)
            print(f"edm {it + 1}/{a.iters}: loss {vals[0]:.4f} (sigma < 0.5: {vals[1]:.4f}, >= 0.5: "
                  f"{vals[2]:.4f}), lr {lr:.2e}, {sec:.0f} s", flush=True)
            acc[:] = 0
            nacc[:] = 0
        if vlog and ((it + 1) % a.val_every == 0 or it + 1 == a.iters):
            ious, miou = stage2_val(st2, val, vscale)
            vlog.add(it + 1, ious, miou, st2)
            st2.train()
            print(f"edm {it + 1}: validation one-step voxel mIoU {100 * miou:.2f} % "
                  f"(best {100 * vlog.best:.2f} at {vlog.best_iter})", flush=True)
        if (it + 1) % a.save_every == 0 and it + 1 < a.iters:
            save_state(out + ".state.pt", it + 1, model, opt, val_extra(vlog), t_used + time.time() - t0)
    if vlog:
        st2.load_state_dict(vlog.best_state)
        print(f"edm: kept the weights of iteration {vlog.best_iter}")
    if a.bn_recal:
        rs = np.random.default_rng(a.seed + 1)
        items = [s2[i] for i in rs.permutation(len(s2))]
        sig_r = np.clip(np.exp(rs.normal(a.p_mean, a.p_std, size=len(items))), smin, smax)
        idx = {id(s): k for k, s in enumerate(items)}

        def fwd(s):
            if s.geo is None:
                s.geo = tm.make_geometry(s.grid_coord, st2.backbone)
            sg = float(sig_r[idx[id(s)]])
            tm.denoise(st2, s.geo, s.x + sg * torch.randn_like(s.x), s.cond, tm.edm_scalings(sg, sd))
        bn_recalibrate(st2, fwd, items, a.bn_recal)
    wall = t_used + time.time() - t0
    save_state(out + ".state.pt", a.iters, model, opt, val_extra(vlog), wall)
    cfg = copy.deepcopy(cfg)
    cfg["sampler"] = "edm:8"
    info = {"phase": "edm", "iters": a.iters, "lr": a.lr, "seed": a.seed, "samples": len(s2),
            "p_mean": a.p_mean, "p_std": a.p_std, "class_weights": w.tolist(), "wall_seconds": round(wall, 1),
            "mirror": a.mirror, **val_info(vlog)}
    write_model_file(out + ".safetensors", cfg, model, info)
    with open(out + ".json", "w") as f:
        json.dump({**info, "data": a.data, "fine_counts_at_L": counts.tolist()}, f, indent=2)
    print(f"edm: wrote {out}.safetensors ({wall:.0f} s)")


def run_cd(a):
    out = os.path.join(a.out, "cd")
    cfg, teacher, s2, counts, w, val = s2_setup(a, "cd", "edm")
    sig = cfg["sigma"]
    sd, smin, smax, rho = (float(sig[k]) for k in ("sigma_data", "sigma_min", "sigma_max", "rho"))
    ts = tm.karras_sigmas(a.cd_steps, smin, smax, rho)
    teacher.eval()
    student = copy.deepcopy(teacher)
    target = copy.deepcopy(teacher).eval()
    for p in list(teacher.parameters()) + list(target.parameters()):
        p.requires_grad_(False)
    st2 = student.stage2
    opt = torch.optim.RAdam(st2.parameters(), lr=a.lr)
    torch.manual_seed(a.seed)
    order = epoch_order(np.random.default_rng(a.seed), len(s2), a.iters)
    steps = np.random.default_rng(a.seed + 2000).integers(0, a.cd_steps - 1, size=a.iters)  # n: t_n -> t_{n+1}
    flips = mirror_draws(a.seed, a.iters, a.mirror)
    dims_y = int(cfg["preprocess"]["grid"]["dims"][1])
    vlog = ValLog(out + ".val.csv", a.resume) if val else None
    vscale = Scalings(lambda sg: tm.consistency_scalings(sg, sd, smin), smax)
    start, t_used = 0, 0.0
    if a.resume and os.path.exists(out + ".state.pt"):
        st = torch.load(out + ".state.pt", weights_only=False)
        student.load_state_dict(st["model"])
        target.load_state_dict(st["extra"]["target"])
        opt.load_state_dict(st["opt"])
        torch.set_rng_state(st["torch_rng"])
        start, t_used = st["iter"], st["seconds"]
        restore_val_best(vlog, st["extra"])
        print(f"cd: resumed at iteration {start}")
    log = Log(out + ".log.csv", ["loss", "loss_lo", "loss_hi"], a.resume)
    t0 = time.time()
    acc, nacc = np.zeros(3), np.zeros(3)
    st2.train()
    for it in range(start, a.iters):
        s = s2[order[it]]
        geo = sample_geometry(s, st2.backbone, bool(flips[it]), dims_y)
        lr = lr_at(it, a.iters, a.lr, a.warmup)
        for g in opt.param_groups:
            g["lr"] = lr
        n = int(steps[it])
        t_lo, t_hi = ts[n], ts[n + 1]
        z = torch.randn_like(s.x)
        x_hi = s.x + t_hi * z
        with torch.no_grad():
            # Heun step of the probability-flow ODE with the teacher, t_hi -> t_lo.
            d1 = (x_hi - tm.denoise(teacher.stage2, geo, x_hi, s.cond, tm.edm_scalings(t_hi, sd))) / t_hi
            x_e = x_hi + (t_lo - t_hi) * d1
            d2 = (x_e - tm.denoise(teacher.stage2, geo, x_e, s.cond, tm.edm_scalings(t_lo, sd))) / t_lo
            x_lo = x_hi + (t_lo - t_hi) * 0.5 * (d1 + d2)
            y = tm.denoise(target.stage2, geo, x_lo, s.cond, tm.consistency_scalings(t_lo, sd, smin))
        f = tm.denoise(st2, geo, x_hi, s.cond, tm.consistency_scalings(t_hi, sd, smin))
        loss = weighted_mse(f, y, w[s.w_idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(st2.parameters(), a.clip)
        opt.step()
        with torch.no_grad():
            for pt, ps in zip(target.stage2.parameters(), st2.parameters()):
                pt.mul_(a.ema).add_(ps, alpha=1.0 - a.ema)
            for bt, bs in zip(target.stage2.buffers(), st2.buffers()):
                bt.copy_(bs)
        v = loss.item()
        acc[0] += v
        nacc[0] += 1
        k = 1 if t_hi < 0.5 else 2
        acc[k] += v
        nacc[k] += 1
        if (it + 1) % a.log_every == 0 or it + 1 == a.iters:
            sec = t_used + time.time() - t0
            vals = acc / np.maximum(nacc, 1)
            log.row(it + 1, vals, lr, sec)
            print(f"cd {it + 1}/{a.iters}: loss {vals[0]:.5f} (t < 0.5: {vals[1]:.5f}, >= 0.5: "
                  f"{vals[2]:.5f}), lr {lr:.2e}, {sec:.0f} s", flush=True)
            acc[:] = 0
            nacc[:] = 0
        if vlog and ((it + 1) % a.val_every == 0 or it + 1 == a.iters):
            ious, miou = stage2_val(st2, val, vscale)
            vlog.add(it + 1, ious, miou, st2)
            st2.train()
            print(f"cd {it + 1}: validation one-step voxel mIoU {100 * miou:.2f} % "
                  f"(best {100 * vlog.best:.2f} at {vlog.best_iter})", flush=True)
        if (it + 1) % a.save_every == 0 and it + 1 < a.iters:
            save_state(out + ".state.pt", it + 1, student, opt, {"target": target.state_dict(), **val_extra(vlog)},
                       t_used + time.time() - t0)
    if vlog:
        st2.load_state_dict(vlog.best_state)
        print(f"cd: kept the weights of iteration {vlog.best_iter}")
    if a.bn_recal:
        rs = np.random.default_rng(a.seed + 1)
        items = [s2[i] for i in rs.permutation(len(s2))]

        def fwd(s):
            if s.geo is None:
                s.geo = tm.make_geometry(s.grid_coord, st2.backbone)
            tm.denoise(st2, s.geo, smax * torch.randn_like(s.x), s.cond, tm.consistency_scalings(smax, sd, smin))
        bn_recalibrate(st2, fwd, items, a.bn_recal)
    wall = t_used + time.time() - t0
    save_state(out + ".state.pt", a.iters, student, opt, {"target": target.state_dict(), **val_extra(vlog)}, wall)
    cfg = copy.deepcopy(cfg)
    cfg["sampler"] = "cd"
    info = {"phase": "cd", "iters": a.iters, "lr": a.lr, "seed": a.seed, "samples": len(s2),
            "cd_steps": a.cd_steps, "ema": a.ema, "class_weights": w.tolist(), "wall_seconds": round(wall, 1),
            "mirror": a.mirror, **val_info(vlog)}
    write_model_file(out + ".safetensors", cfg, student, info)
    with open(out + ".json", "w") as f:
        json.dump({**info, "data": a.data, "fine_counts_at_L": counts.tolist()}, f, indent=2)
    print(f"cd: wrote {out}.safetensors ({wall:.0f} s)")


# ----------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------

DEFAULTS = {
    "stage1": dict(iters=1000, lr=2e-3, warmup=50, class_power=0.5, class_cap=5.0),
    "edm": dict(iters=1000, lr=1e-3, warmup=50, class_power=0.25, class_cap=2.0),
    "cd": dict(iters=300, lr=2e-4, warmup=20, class_power=0.25, class_cap=2.0),
}


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("phase", choices=["stage1", "edm", "cd", "all"])
    p.add_argument("--data", nargs="+", required=True, help="`semradiff dataset build` directories")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--base", help="`semradiff init-model` file (stage1 / all)")
    p.add_argument("--iters", type=int, help="iterations (one sample each); per-phase default")
    p.add_argument("--stage1-iters", type=int)
    p.add_argument("--edm-iters", type=int)
    p.add_argument("--cd-iters", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--warmup", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip")
    p.add_argument("--class-power", type=float,
                   help="class weights w_c = min(cap, (n_max / n_c)^power); default 0.5 (stage1), 0.25 (edm, cd)")
    p.add_argument("--class-cap", type=float, help="largest class weight; default 5 (stage1), 2 (edm, cd)")
    p.add_argument("--bn-momentum", type=float, default=0.1)
    p.add_argument("--bn-recal", type=int, default=64,
                   help="re-estimate BatchNorm statistics over this many samples at the end (0: off)")
    p.add_argument("--p-mean", type=float, default=-1.2, help="ln sigma ~ N(p_mean, p_std^2)")
    p.add_argument("--p-std", type=float, default=1.2)
    p.add_argument("--cd-steps", type=int, default=18, help="N of the distillation discretisation")
    p.add_argument("--ema", type=float, default=0.95, help="target-network EMA rate mu")
    p.add_argument("--log-every", type=int, default=20)
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--mirror", action="store_true",
                   help="augmentation: each iteration mirrors its sample in y (azimuth) with probability 1/2")
    p.add_argument("--val", nargs="+", help="validation `dataset build` directories: the phase keeps the "
                   "weights of its best validation check (voxel mIoU, full-ring frames only)")
    p.add_argument("--val-every", type=int, default=250, help="iterations between validation checks")
    return p.parse_args(argv)


def with_phase(a, phase):
    b = copy.copy(a)
    d = DEFAULTS[phase]
    per = getattr(a, f"{phase}_iters", None) if phase != "stage1" else a.stage1_iters
    b.iters = per or a.iters or d["iters"]
    b.lr = a.lr or d["lr"]
    b.warmup = a.warmup if a.warmup is not None else d["warmup"]
    b.class_power = a.class_power if a.class_power is not None else d["class_power"]
    b.class_cap = a.class_cap if a.class_cap is not None else d["class_cap"]
    return b


def main(argv=None):
    a = parse(argv)
    torch.set_num_threads(1)
    os.makedirs(a.out, exist_ok=True)
    t0 = time.time()
    phases = ["stage1", "edm", "cd"] if a.phase == "all" else [a.phase]
    for ph in phases:
        b = with_phase(a, ph)
        if ph == "stage1":
            if not a.base:
                raise SystemExit("stage1 needs --base (a `semradiff init-model` file)")
            base_cfg, base_sd = read_model_file(a.base)
            run_stage1(b, base_cfg, base_sd)
        elif ph == "edm":
            run_edm(b)
        else:
            run_cd(b)
    print(f"done: {', '.join(phases)} in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
