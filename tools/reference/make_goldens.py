#!/usr/bin/env python3
"""Regenerate tests/golden/ptv3_* and semradiff_tiny_io from the PyTorch reference.

    python3 tools/reference/make_goldens.py            # writes into tests/golden/
    python3 tools/reference/make_goldens.py --out DIR  # elsewhere (e.g. to diff)
    python3 tools/reference/make_goldens.py --only semradiff --semradiff BIN
        # only semradiff_tiny_io, its Stage I input recomputed with the
        # `semradiff` binary BIN (simulate + preprocess); without --semradiff
        # (or $SEMRADIFF_BIN) the input is taken from the existing golden

Deterministic: same files (byte for byte) on every run with the pinned
versions of tools/reference/requirements.txt.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from semradiff_ref import generated_weights as gw  # noqa: E402
from semradiff_ref import model as srd  # noqa: E402
from semradiff_ref import ptv3  # noqa: E402
from semradiff_ref.st_io import save as save_file  # noqa: E402

torch.set_num_threads(1)

REPO = HERE.parents[1]
GRID = (150, 150, 100)  # RCC grid X x Y x Z (semradiff.md)

TINY_SEED = 42           # weight seed of the tiny golden
TINY_SCENE_SEED = 1001   # scene seed of the tiny golden
OURSM_SEED = 7           # weight seed of the ours-m golden
OURSM_SCENE_SEED = 2002  # scene seed of the ours-m golden
ORDERS_SEED = 99         # weight seed of the order-coverage golden
ORDERS_SCENE_SEED = 3003

# Order-coverage case (not a shipped preset): in the presets' goldens the
# Hilbert orders never matter (tiny has one block per stage, so only "z" is
# used; ours-m reaches hilbert only at enc3, where N <= P makes the order
# irrelevant). This config uses every order in attention with N > P,
# clusters by a Hilbert code (order[0]), pools with strides 2 and 4 and uses
# head dim 8 (scale 8^-0.5, not exact in f32) and patch 48.
ORDERS_CONFIG = dict(
    in_channels=2, order=["hilbert", "z-trans", "hilbert-trans", "z"], stride=[2, 4],
    enc_depths=[4, 4, 1], enc_channels=[16, 32, 64], enc_num_head=[2, 4, 4], enc_patch_size=[48, 48, 48],
    dec_depths=[4, 1], dec_channels=[16, 32], dec_num_head=[2, 2], dec_patch_size=[48, 48],
    mlp_ratio=4, qkv_bias=True, qk_scale=None, pre_norm=True)
ORDERS_WINDOW = ((0, 64), (43, 107), (40, 72))  # crop of the RCC scene: a 64 x 64 x 32 grid

# semradiff_tiny_io: the whole model (both stages) on a simulated, pre-processed frame
SRD_FILE = "semradiff_tiny_io.safetensors"
SRD_PRESET = "tiny"
SRD_WEIGHT_SEED = 7        # GENERATED_WEIGHTS.md seed, hashed names = full keys
SRD_SIM = {"preset": "tiny", "frames": 5, "seed": 1}  # `semradiff simulate`
SRD_FRAME = 4              # the last frame: K = 5 frames accumulated
SRD_Z_SEED = 1234          # numpy default_rng seed of the fixed stage2.z
SRD_PIPELINE_SEED = 1      # Noise::new(seed) of the pipeline.* tensors
SRD_EDM_STEPS = 3          # stage2.edm3: schedule steps (5 evaluations)
SRD_TOL = 1e-4


# ----------------------------------------------------------------------------
# Radar-like scene
# ----------------------------------------------------------------------------


def radar_scene(seed: int, n_ground: int, n_clutter: int, n_poles: int, n_trees: int,
                x_extent: int = 90, y_extent: int = 80):
    """A synthetic radar voxel scene in the 150 x 150 x 100 RCC grid.

    Ground plane with a gentle slope and undulation (sparse returns, thinning
    with range), poles, sagging wires between consecutive poles, tree blobs
    (trunk + crown), random clutter; the structures lie mostly at short
    range (x < x_extent) inside a band of y_extent voxels around the axis. Returns (grid_coord int32 [N,3] in a
    random row order, feat f32 [N,2] = [normalised intensity, CFAR flag]).
    """
    rng = np.random.default_rng(seed)
    X, Y, Z = GRID
    pts, power, pdet = [], [], []

    def ground_z(x, y):
        return np.rint(55 + 0.05 * x - 0.03 * y + 1.5 * np.sin(x / 23.0) * np.cos(y / 31.0)).astype(np.int64)

    def add(p, pw, pd):
        p = np.asarray(p, dtype=np.int64).reshape(-1, 3)
        pts.append(p)
        power.append(np.broadcast_to(np.asarray(pw, dtype=np.float64), (len(p),)).copy())
        pdet.append(np.broadcast_to(np.asarray(pd, dtype=np.float64), (len(p),)).copy())

    # ground: patchy returns (radar sees ground in clumps), denser at short range
    gx, gy = [], []
    while sum(len(a) for a in gx) < n_ground:
        cx = int(x_extent * rng.random() ** 1.5)   # more patches near the sensor
        cy = int(Y / 2 + (rng.random() - 0.5) * y_extent)
        r = float(rng.uniform(2.5, 6.0))
        ox, oy = np.meshgrid(np.arange(-6, 7), np.arange(-6, 7), indexing="ij")
        m = (ox ** 2 + oy ** 2 <= r * r) & (rng.random(ox.shape) < 0.85)
        gx.append((cx + ox[m]).ravel())
        gy.append((cy + oy[m]).ravel())
    x = np.concatenate(gx)[:n_ground]
    y = np.concatenate(gy)[:n_ground]
    z = ground_z(x, y)
    add(np.stack([x, y, z], 1), rng.lognormal(0.0, 0.8, x.size) / (1 + np.abs(x) / 40.0), 0.08)

    # poles (vertical, ~7 m), in a row like an orchard / power line
    pole_xy = []
    for k in range(n_poles):
        px = int(15 + k * ((x_extent - 20) / max(1, n_poles - 1)) + rng.integers(-3, 4))
        py = int(Y / 2 - y_extent / 4 + 8 * k + rng.integers(-4, 5)) % Y
        pole_xy.append((px, py))
    tops = []
    for px, py in pole_xy:
        gz = int(ground_z(np.array(px), np.array(py)))
        h = int(rng.integers(20, 27))
        zz = np.arange(gz + 1, min(Z, gz + h + 1))
        zz = zz[rng.random(zz.size) < 0.85]
        add(np.stack([np.full_like(zz, px), np.full_like(zz, py), zz], 1),
            rng.lognormal(2.0, 0.4, zz.size), 0.7)
        tops.append((px, py, min(Z - 1, gz + h)))

    # sagging wires between consecutive pole tops (two wires, 0 and -2 voxels)
    for (x0, y0, z0), (x1, y1, z1) in zip(tops[:-1], tops[1:]):
        for dz in (0, -2):
            L = int(max(abs(x1 - x0), abs(y1 - y0)) * 2 + 2)
            t = np.linspace(0.0, 1.0, L)
            sag = 4.0 + 0.05 * L
            wx = np.rint(x0 + t * (x1 - x0))
            wy = np.rint(y0 + t * (y1 - y0))
            wz = np.rint(z0 + dz + t * (z1 - z0) - sag * 4 * t * (1 - t))
            w = np.unique(np.stack([wx, wy, wz], 1).astype(np.int64), axis=0)
            w = w[rng.random(len(w)) < 0.75]
            add(w, rng.lognormal(1.2, 0.5, len(w)), 0.5)

    # trees: trunk + ellipsoidal crown blob
    for _ in range(n_trees):
        cx = int(rng.integers(10, x_extent))
        cy = int(Y / 2 + (rng.random() - 0.5) * y_extent)
        gz = int(ground_z(np.array(cx), np.array(cy)))
        trunk = np.arange(gz + 1, gz + 8)
        add(np.stack([np.full_like(trunk, cx), np.full_like(trunk, cy), trunk], 1),
            rng.lognormal(1.0, 0.4, trunk.size), 0.4)
        m = int(rng.integers(120, 220))
        c = np.array([cx, cy, gz + 12]) + rng.normal(0, 1, (m, 3)) * np.array([3.5, 3.5, 3.0])
        add(np.rint(c), rng.lognormal(0.8, 0.6, m), 0.3)

    # clutter
    c = np.stack([rng.integers(0, X, n_clutter), rng.integers(0, Y, n_clutter),
                  rng.integers(0, Z, n_clutter)], 1)
    add(c, rng.lognormal(-0.5, 1.0, n_clutter), 0.05)

    p = np.concatenate(pts)
    pw = np.concatenate(power)
    pd = np.concatenate(pdet)
    inside = np.all((p >= 0) & (p < np.array(GRID)), axis=1)
    p, pw, pd = p[inside], pw[inside], pd[inside]
    # voxelise: non-coherent accumulation of power, CFAR flag if any detection
    det = rng.random(len(p)) < pd
    uniq, inv = np.unique(p, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    acc = np.zeros(len(uniq))
    np.add.at(acc, inv, pw)
    flag = np.zeros(len(uniq))
    np.maximum.at(flag, inv, det.astype(np.float64))
    lp = np.log(acc)
    inten = (lp - lp.min()) / (lp.max() - lp.min()) if lp.max() > lp.min() else np.ones_like(lp)
    perm = rng.permutation(len(uniq))  # arbitrary input row order
    grid = uniq[perm].astype(np.int32)
    feat = np.stack([inten[perm], flag[perm]], 1).astype(np.float32)
    return grid, feat


# ----------------------------------------------------------------------------
# Goldens
# ----------------------------------------------------------------------------


def run(cfg: dict, sd: dict, grid: np.ndarray, feat: np.ndarray, cpe_after_unpool: str):
    model = ptv3.build(cfg, sd, cpe_after_unpool=cpe_after_unpool)
    y, outs = model(torch.from_numpy(grid.astype(np.int64)), torch.from_numpy(feat))
    tensors = {"grid_coord": torch.from_numpy(grid).contiguous(),
               "feat": torch.from_numpy(feat).contiguous(),
               "out.feat": y.contiguous()}
    for k, v in outs.items():
        if k.endswith("grid_coord"):
            v = v.to(torch.int32)
        tensors["out." + k] = v.contiguous().clone()
    return tensors


def stage_counts(tensors: dict) -> dict:
    return {k[len("out."):-len(".grid_coord")]: int(v.shape[0])
            for k, v in tensors.items() if k.endswith(".grid_coord")}


def patch_notes(cfg: dict, counts: dict) -> list:
    notes = []
    S = len(cfg["enc_depths"])
    for s in range(S):
        n, p = counts[f"enc{s}"], cfg["enc_patch_size"][s]
        notes.append(f"enc{s}: N={n} P={p} " + ("single patch" if n <= p else f"N mod P = {n % p}"))
    for s in range(S - 1):
        n, p = counts[f"dec{s}"], cfg["dec_patch_size"][s]
        notes.append(f"dec{s}: N={n} P={p} " + ("single patch" if n <= p else f"N mod P = {n % p}"))
    return notes


# ----------------------------------------------------------------------------
# semradiff_tiny_io
# ----------------------------------------------------------------------------


def srd_input_recipe() -> dict:
    """How the Stage I input is made (recorded in the golden's metadata)."""
    sim = SRD_SIM
    f = f"{SRD_FRAME:06d}"
    return {
        "simulate": f"semradiff simulate --preset {sim['preset']} --frames {sim['frames']} --seed {sim['seed']} --out SEQ",
        "simulate_defaults": "dtype f32, no --pose-noise, receiver noise and multipath on, array 16x24, "
                             "snr-ref 45 dB (output identical for any --threads)",
        "cubes": "each SEQ/NNNNNN.safetensors tensor `cube` (F32 [48, 32, 64]) written unchanged as "
                 "CUBES/NNNNNN.npy (<f4, C order)",
        "preprocess": "semradiff preprocess --sensor tiny --cubes CUBES --poses SEQ/poses.tum --out PRE",
        "frame": SRD_FRAME,
        "frames_accumulated": 5,
        "input": [f"PRE/{f}_voxel_index.npy", f"PRE/{f}_features.npy"],
        "rows": "preprocess output order: ascending flat voxel key (x Y + y) Z + z",
    }


def _run(cmd, cwd):
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed:\n{r.stdout}\n{r.stderr}")
    return r.stdout


def srd_simulate_input(binary: str):
    """Runs simulate + preprocess (srd_input_recipe) with `binary` in a
    temporary directory. Returns (grid_coord int32 [M,3], feat f32 [M,2], preprocess cfg)."""
    from safetensors.numpy import load_file as load_np
    binary = str(Path(binary).resolve())
    sim = SRD_SIM
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        _run([binary, "simulate", "--preset", sim["preset"], "--frames", str(sim["frames"]),
              "--seed", str(sim["seed"]), "--out", "SEQ"], t)
        (t / "CUBES").mkdir()
        names = json.loads((t / "SEQ" / "sequence.json").read_text())["frame_files"]
        for name in names:
            cube = load_np(str(t / "SEQ" / name))["cube"]
            assert cube.dtype == np.float32 and cube.shape == (48, 32, 64), (cube.dtype, cube.shape)
            np.save(t / "CUBES" / name.replace(".safetensors", ".npy"), np.ascontiguousarray(cube, dtype="<f4"))
        _run([binary, "preprocess", "--sensor", "tiny", "--cubes", "CUBES", "--poses", "SEQ/poses.tum",
              "--out", "PRE"], t)
        f = f"{SRD_FRAME:06d}"
        grid = np.load(t / "PRE" / f"{f}_voxel_index.npy")
        feat = np.load(t / "PRE" / f"{f}_features.npy")
        pre = json.loads((t / "PRE" / "preprocess.json").read_text())
        seq_cfg = json.loads((t / "SEQ" / "sequence.json").read_text())["config"]
    assert pre["config"] == srd.TINY_PREPROCESS == seq_cfg, "tiny sensor config changed"
    assert pre["frames"][SRD_FRAME]["accumulated_frames"] == 5
    assert grid.dtype == np.int32 and feat.dtype == np.float32
    return grid, feat, pre["config"]


def srd_input_from_golden(path: Path):
    from safetensors.numpy import load_file as load_np
    t = load_np(str(path))
    return t["input.grid_coord"], t["input.feat"]


def _i32(a):
    return torch.from_numpy(np.ascontiguousarray(np.asarray(a), dtype=np.int32))


def _f32(a):
    return torch.from_numpy(np.ascontiguousarray(np.asarray(a), dtype=np.float32))


def _min_gap(x):
    s = np.sort(np.asarray(x, dtype=np.float64), axis=1)
    return float((s[:, -1] - s[:, -2]).min())


def srd_golden(grid: np.ndarray, feat: np.ndarray):
    """All tensors and metadata of semradiff_tiny_io from its Stage I input."""
    cfg = srd.model_config(SRD_PRESET, srd.TINY_PREPROCESS, sampler="cd", decoder_cpe="skip")
    model = srd.build(cfg, srd.generated_state_dict(cfg, SRD_WEIGHT_SEED))
    S = model.classes
    sig = model.sigma
    smax = np.float32(sig.sigma_max)
    s1 = srd.run_stage1(model, grid, feat)
    g2 = s1["grid_coord"]
    L = g2.shape[0]
    net = model.network(g2, s1["condition"])
    c = sig.consistency(smax)
    emb = model.stage2.sigma_embed(c.c_noise).numpy()
    z = np.random.default_rng(SRD_Z_SEED).standard_normal((L, S), dtype=np.float32)
    x = smax * z
    F_out = net(c.c_in * x, c.c_noise)
    cd1 = srd.consistency_sample(net, sig, [smax], [z])
    cd1_ref, _ = srd.apply(net, c, x)
    assert np.array_equal(cd1, cd1_ref) and np.array_equal(cd1, c.c_skip * x + c.c_out * F_out)
    cd1_labels, cd1_rows, cd1_pts = srd.output_points(cd1, g2, cfg["preprocess"])
    edm, evals = srd.edm_heun_sample(net, sig, SRD_EDM_STEPS, z)
    assert evals == 2 * SRD_EDM_STEPS - 1
    edm_labels = srd.argmax_lower(edm)
    pipe = srd.run_pipeline(model, grid, feat, SRD_PIPELINE_SEED, "cd")
    assert np.array_equal(pipe["stage1"]["keep"], s1["keep"])
    tensors = {
        "input.grid_coord": _i32(grid),
        "input.feat": _f32(feat),
        "stage1.backbone_out": _f32(s1["backbone_out"]),
        "stage1.struct_mask": _f32(s1["struct_mask"]),
        "stage1.sem_logits": _f32(s1["sem_logits"]),
        "stage1.labels": _i32(s1["labels"]),
        "stage1.keep": _i32(s1["keep"]),
        "stage1.condition": _f32(s1["condition"]),
        "stage2.sigma_emb": _f32(emb),
        "stage2.z": _f32(z),
        "stage2.F": _f32(F_out),
        "stage2.cd1.x0": _f32(cd1),
        "stage2.cd1.labels": _i32(cd1_labels),
        "output.cd1.points": _f32(cd1_pts),
        "stage2.edm3.x0": _f32(edm),
        "stage2.edm3.labels": _i32(edm_labels),
        "pipeline.z": _f32(pipe["z"]),
        "pipeline.cd1.x0": _f32(pipe["x0"]),
        "pipeline.cd1.labels": _i32(pipe["labels"]),
        "pipeline.cd1.points": _f32(pipe["points"]),
    }
    ties = {
        "stage1.labels": srd.near_ties(s1["sem_logits"], SRD_TOL).tolist(),
        "stage2.cd1.labels": srd.near_ties(cd1, SRD_TOL).tolist(),
        "stage2.edm3.labels": srd.near_ties(edm, SRD_TOL).tolist(),
        "pipeline.cd1.labels": srd.near_ties(pipe["x0"], SRD_TOL).tolist(),
    }
    gaps = {
        "stage1.labels": _min_gap(s1["sem_logits"]),
        "stage2.cd1.labels": _min_gap(cd1),
        "stage2.edm3.labels": _min_gap(edm),
        "pipeline.cd1.labels": _min_gap(pipe["x0"]),
    }
    sched = sig.edm_schedule(SRD_EDM_STEPS)
    counts = {"M": int(grid.shape[0]), "L": int(L), "N_cd1": int(cd1_pts.shape[0]),
              "N_pipeline_cd1": int(pipe["points"].shape[0])}
    meta = {
        "config": srd.config_json(cfg),
        "seed": str(SRD_WEIGHT_SEED),
        "weights": "generated",
        "weights_note": "GENERATED_WEIGHTS.md, name = the full key (stage1.backbone.embedding.stem.conv.weight, ...)",
        "stage1_input": json.dumps(srd_input_recipe(), sort_keys=True),
        "z": json.dumps({"generator": "numpy.random.default_rng(seed).standard_normal((L, S), dtype=float32)",
                         "seed": SRD_Z_SEED}, sort_keys=True),
        "pipeline.seed": str(SRD_PIPELINE_SEED),
        "pipeline.sampler": "cd",
        "edm_steps": str(SRD_EDM_STEPS),
        "edm_schedule": json.dumps([float(v) for v in sched]),
        "edm_schedule_bits": json.dumps([gw.f32_hex(v) for v in sched]),
        "counts": json.dumps(counts, sort_keys=True),
        "near_ties": json.dumps(ties, sort_keys=True),
        "near_tie_rule": "rows whose top-2 values differ by <= 2e-4 max(1, |top|)",
        "min_top2_gap": json.dumps({k: float(np.float32(v)) for k, v in gaps.items()}, sort_keys=True),
        "tolerance": "|rust - ref| <= 1e-4 * max(1, |ref|); integers exact (labels: except near_ties rows)",
    }
    return tensors, meta


def write_semradiff(out: Path, binary: str | None, meta_w: dict):
    golden = REPO / "tests" / "golden" / SRD_FILE
    if binary:
        grid, feat, _ = srd_simulate_input(binary)
        src = f"recomputed with {Path(binary).name}"
    elif (out / SRD_FILE).exists() or golden.exists():
        path = out / SRD_FILE if (out / SRD_FILE).exists() else golden
        grid, feat = srd_input_from_golden(path)
        src = f"input taken from {path.name}"
    else:
        raise SystemExit(f"{SRD_FILE}: no existing golden to take the Stage I input from; pass "
                         "--semradiff PATH/TO/semradiff (cargo build --release -p semradiff-tools)")
    tensors, meta = srd_golden(grid, feat)
    save_file(tensors, str(out / SRD_FILE), metadata={**meta, **meta_w})
    print(f"semradiff tiny ({src}):", meta["counts"], "near ties", meta["near_ties"])


def write_qk1e30(out: Path, meta: dict):
    """ptv3_tiny_qk1e30_out: the tiny golden's weights and input with
    qk_scale = 1e30. The attention scores (~1e31) are finite in f32, so the
    softmax is one-hot and the output finite: the answer every kernel set
    must give (tools/tests/backbone_run.rs)."""
    cfg = ptv3.preset("tiny", in_channels=2)
    cfg["qk_scale"] = 1e30
    sd = gw.generate_state_dict(ptv3.state_shapes(ptv3.preset("tiny", in_channels=2)), TINY_SEED)
    grid, feat = radar_scene(TINY_SCENE_SEED, n_ground=800, n_clutter=30, n_poles=4, n_trees=3)
    t = run(cfg, sd, grid, feat, meta["cpe_after_unpool"])
    y = t["out.feat"]
    assert torch.isfinite(y).all(), "qk_scale 1e30 gave a non-finite output"
    save_file({"out.feat": y}, str(out / "ptv3_tiny_qk1e30_out.safetensors"),
              metadata={"config": json.dumps(cfg, sort_keys=True), "seed": str(TINY_SEED),
                        "scene_seed": str(TINY_SCENE_SEED), "weights": "ptv3_tiny_weights.safetensors",
                        "input": "ptv3_tiny_io.safetensors (grid_coord, feat)", **meta})
    print(f"tiny qk_scale 1e30: out.feat {tuple(y.shape)}, max |x| {y.abs().max().item():.4f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(REPO / "tests" / "golden"))
    ap.add_argument("--cpe-after-unpool", choices=ptv3.CPE_AFTER_UNPOOL, default="skip",
                    help="skip: Pointcept's actual behaviour and the committed goldens (default); "
                         "sum: ptv3.md as written (see README)")
    ap.add_argument("--print-keys", metavar="PRESET", choices=["tiny", "ours-m", "ours-l"],
                    help="print the state_dict keys and shapes of a preset and exit")
    ap.add_argument("--print-model-keys", metavar="PRESET", choices=list(srd.PRESETS),
                    help="print the full Sem-RaDiff model's keys and shapes (both stages) of a preset and exit")
    ap.add_argument("--only", choices=["all", "ptv3", "semradiff", "qk1e30"], default="all",
                    help="which goldens to write (default all)")
    ap.add_argument("--semradiff", metavar="BIN", default=os.environ.get("SEMRADIFF_BIN"),
                    help="the `semradiff` binary: recompute the Stage I input of semradiff_tiny_io "
                         "(simulate + preprocess); default $SEMRADIFF_BIN, else reuse the existing golden's input")
    args = ap.parse_args(argv)
    if args.print_keys:
        for k, shp in ptv3.state_shapes(ptv3.preset(args.print_keys)).items():
            print(f"{k} {list(shp)}")
        return
    if args.print_model_keys:
        cfg = srd.model_config(args.print_model_keys)
        for k, shp in srd.state_shapes(cfg).items():
            print(f"{k} {list(shp)}")
        print("#", json.dumps(srd.param_count(cfg), sort_keys=True))
        return
    mode = args.cpe_after_unpool
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta_w = {"generator": "tools/reference/make_goldens.py",
              "torch": torch.__version__, "numpy": np.__version__}
    meta_common = dict(meta_w, cpe_after_unpool=mode)
    if args.only in ("all", "semradiff"):
        write_semradiff(out, args.semradiff, meta_w)
    if args.only == "semradiff":
        return
    if args.only in ("all", "qk1e30"):
        write_qk1e30(out, meta_common)
    if args.only == "qk1e30":
        return

    # --- tiny: weights stored + io --------------------------------------
    cfg = ptv3.preset("tiny", in_channels=2)
    cfg_json = json.dumps(cfg, sort_keys=True)
    sd = gw.generate_state_dict(ptv3.state_shapes(cfg), TINY_SEED)
    save_file({"backbone." + k: v.contiguous() for k, v in sd.items()},
              str(out / "ptv3_tiny_weights.safetensors"),
              metadata={"seed": str(TINY_SEED), "config": cfg_json,
                        "note": "generated weights (GENERATED_WEIGHTS.md); hashed names are the keys without 'backbone.'",
                        **meta_w})
    grid, feat = radar_scene(TINY_SCENE_SEED, n_ground=800, n_clutter=30, n_poles=4, n_trees=3)
    t = run(cfg, sd, grid, feat, mode)
    counts = stage_counts(t)
    save_file(t, str(out / "ptv3_tiny_io.safetensors"),
              metadata={"config": cfg_json, "seed": str(TINY_SEED), "scene_seed": str(TINY_SCENE_SEED),
                        "weights": "ptv3_tiny_weights.safetensors",
                        "stage_points": json.dumps(counts), **meta_common})
    print("tiny:", counts)
    for n in patch_notes(cfg, counts):
        print("   ", n)

    # --- ours-m: weights generated from the seed, not stored -------------
    cfg = ptv3.preset("ours-m", in_channels=2)
    cfg_json = json.dumps(cfg, sort_keys=True)
    sd = gw.generate_state_dict(ptv3.state_shapes(cfg), OURSM_SEED)
    grid, feat = radar_scene(OURSM_SCENE_SEED, n_ground=700, n_clutter=25, n_poles=4, n_trees=3)
    t = run(cfg, sd, grid, feat, mode)
    counts = stage_counts(t)
    save_file(t, str(out / "ptv3_oursm_io.safetensors"),
              metadata={"config": cfg_json, "seed": str(OURSM_SEED), "scene_seed": str(OURSM_SCENE_SEED),
                        "weights": "generated", "stage_points": json.dumps(counts), **meta_common})
    print("ours-m:", counts)
    for n in patch_notes(cfg, counts):
        print("   ", n)
    # --- order coverage: custom config, generated weights, 64 x 64 x 32 grid
    cfg = dict(ORDERS_CONFIG)
    cfg_json = json.dumps(cfg, sort_keys=True)
    sd = gw.generate_state_dict(ptv3.state_shapes(cfg), ORDERS_SEED)
    grid, feat = radar_scene(ORDERS_SCENE_SEED, n_ground=250, n_clutter=10, n_poles=3, n_trees=1,
                             x_extent=60, y_extent=50)
    lo = np.array([w[0] for w in ORDERS_WINDOW])
    hi = np.array([w[1] for w in ORDERS_WINDOW])
    keep = np.all((grid >= lo) & (grid < hi), axis=1)
    grid, feat = (grid[keep] - lo).astype(np.int32), feat[keep]
    t = run(cfg, sd, grid, feat, mode)
    counts = stage_counts(t)
    save_file(t, str(out / "ptv3_orders_io.safetensors"),
              metadata={"config": cfg_json, "seed": str(ORDERS_SEED), "scene_seed": str(ORDERS_SCENE_SEED),
                        "weights": "generated", "stage_points": json.dumps(counts), **meta_common})
    print("orders:", counts)
    for n in patch_notes(cfg, counts):
        print("   ", n)
    for f in sorted(out.glob("ptv3_*.safetensors")):
        print(f"{f.name}: {f.stat().st_size} bytes")


if __name__ == "__main__":
    main()
