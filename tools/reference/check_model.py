#!/usr/bin/env python3
"""Checks a trained model file against the eval-mode reference and the Rust
runtime:

    python3 tools/reference/check_model.py --model MODEL.safetensors --samples BUILTDIR \
        --run RUNDIR [--frames 5,15,29] [--seed 0] [--sampler edm:N [--edm-on-student]]

1. loads MODEL with `semradiff_ref.model.build` (strict: exactly the keys of
   docs/model-format.md; version 1 or 2, the EDM teacher `teacher.*` when
   the configuration records one);
2. on the given frames of BUILTDIR (`semradiff dataset build` of the
   sequence RUNDIR was run on, with the model's `preprocess` section):
   the trainer's forward (`train_model`, eval mode) gives the reference's
   Stage I outputs;
3. `model.run_pipeline` (Stage I -> Stage II with the runtime's noise for
   `--seed`, the model's default sampler or `--sampler`; `edm:N` on the
   teacher unless `--edm-on-student`) gives the same points, in the
   same order, as `semradiff run --model MODEL --seed SEED [--sampler ...]` wrote
   (RUNDIR/NNNNNN.ply), up to labels of near-tied rows.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from semradiff_ref import eval_points as ev  # noqa: E402
from semradiff_ref import model as srd  # noqa: E402
from semradiff_ref import train_model as tm  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--model", required=True)
    p.add_argument("--samples", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--frames", default="5,15,29")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sampler", help="the sampler `semradiff run` used (default: the model's)")
    p.add_argument("--edm-on-student", action="store_true", help="as `semradiff run --edm-on-student`")
    a = p.parse_args(argv)
    t, meta = ev.read_safetensors(a.model)
    cfg = json.loads(meta["semradiff.model"])
    sd = {k: torch.from_numpy(np.array(v, dtype=np.float32)) for k, v in t.items()}
    ref = srd.build(cfg, sd)
    trainable = tm.build_trainable(cfg, sd).eval()
    with open(os.path.join(a.samples, "build.json")) as f:
        b = json.load(f)
    if b["config"] != cfg["preprocess"]:
        raise SystemExit("the samples were built with another pre-processing configuration than the model's")
    ok = True
    for i in [int(x) for x in a.frames.split(",")]:
        s, _ = ev.read_safetensors(os.path.join(a.samples, b["files"][i]))
        g, feat = s["voxel_index"].astype(np.int64), s["features"].astype(np.float32)
        out = srd.run_pipeline(ref, g, feat, seed=a.seed, sampler=a.sampler, edm_on_student=a.edm_on_student)
        s1 = out["stage1"]
        with torch.no_grad():
            geo = tm.make_geometry(torch.from_numpy(g), trainable.stage1.backbone)
            st_logit, sem = tm.stage1_forward(trainable.stage1, geo, torch.from_numpy(feat))
        d_st = float(np.abs(torch.sigmoid(st_logit).numpy() - s1["struct_mask"]).max())
        d_sem = float(np.abs(sem.numpy() - s1["sem_logits"]).max())
        xyz, lab = ev.read_ply(os.path.join(a.run, f"{i:06d}.ply"))
        pts = out["points"]
        same_n = len(pts) == len(xyz)
        if same_n:
            d_pos = float(np.abs(pts[:, :3] - xyz).max()) if len(xyz) else 0.0
            lab_agree = float((pts[:, 3].astype(np.uint8) == lab).mean()) if len(xyz) else 1.0
        else:
            d_pos, lab_agree = float("nan"), float("nan")
        near = len(srd.near_ties(out["x0"]))
        print(f"frame {i}: M {len(g)}, L {len(s1['keep'])}, N reference {len(pts)} / runtime {len(xyz)}; "
              f"trainer vs reference Stage I: |dy_st| {d_st:.2e}, |dlogits| {d_sem:.2e}; "
              f"positions max |d| {d_pos:.2e}, labels agree {100 * lab_agree:.2f} % ({near} near-tied rows)")
        ok &= same_n and d_pos == 0.0 and d_st < 1e-4 and d_sem < 1e-3 and lab_agree >= 0.99
    print("OK" if ok else "MISMATCH")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
