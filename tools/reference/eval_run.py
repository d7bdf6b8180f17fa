#!/usr/bin/env python3
"""The paper's metrics of `semradiff run` outputs and of the CFAR detections
on one sequence (for the model card; `semradiff eval` is the Rust command).

    python3 tools/reference/eval_run.py --data SEQDIR --run RUNDIR [--run RUNDIR2 ...] \
        [--oracle BUILTDIR] [--json REPORT.json]

- `--data`: a `semradiff simulate` sequence (LiDAR ground truth, `cfar_flat`).
- `--run`: `semradiff run --data SEQDIR` output directories (NNNNNN.ply).
- `--oracle`: a `semradiff dataset build` directory of the same sequence:
  also scores the voxel centres of the M Stage I voxels whose fine label is
  not free (the best any model on that pre-processing can output).

Counts are pooled over all frames (as `semradiff dataset check` does for
CFAR); definitions in semradiff_ref/eval_points.py.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from semradiff_ref import eval_points as ev  # noqa: E402


def fmt(v):
    return "   -  " if v is None else f"{100 * v:6.2f}"


def main(argv=None):
    p = argparse.ArgumentParser(description="paper metrics of semradiff run outputs vs CFAR")
    p.add_argument("--data", required=True)
    p.add_argument("--run", action="append", default=[])
    p.add_argument("--oracle")
    p.add_argument("--json")
    a = p.parse_args(argv)
    with open(os.path.join(a.data, "sequence.json")) as f:
        meta = json.load(f)
    rows = {"cfar": ev.Pooled()}
    runs = {r: ev.Pooled() for r in a.run}
    oracle = ev.Pooled() if a.oracle else None
    obuild = None
    if a.oracle:
        with open(os.path.join(a.oracle, "build.json")) as f:
            obuild = json.load(f)
    for i, t in ev.sequence_frames(a.data):
        gt, gl = t["lidar_xyz"], t["lidar_label"]
        rows["cfar"].add(ev.detection_points(meta, t["cfar_flat"]), None, gt, gl)
        for r, pooled in runs.items():
            xyz, lab = ev.read_ply(os.path.join(r, f"{i:06d}.ply"))
            pooled.add(xyz, lab, gt, gl)
        if oracle is not None:
            s, _ = ev.read_safetensors(os.path.join(a.oracle, obuild["files"][i]))
            keep = s["fine_label"] > 0
            xyz = ev.voxel_centres(s["voxel_index"][keep], obuild["config"])
            oracle.add(xyz, s["fine_label"][keep], gt, gl)
    rows.update({os.path.basename(os.path.normpath(r)): v for r, v in runs.items()})
    if oracle is not None:
        rows["oracle (fine label at M)"] = oracle
    report = {k: v.report() for k, v in rows.items()}
    print(f"{a.data}: {meta['frames']} frames, seed {meta['seed']}; pooled counts; percent")
    print(f"{'':26s} {'pts/fr':>7s} | tau 0.25: {'IoU':>6s} {'prec':>6s} {'rec':>6s} {'cov':>6s} {'mIoU':>6s}"
          f" | tau 0.5: {'IoU':>6s} {'prec':>6s} {'rec':>6s} {'cov':>6s} {'mIoU':>6s}")
    for k, r in report.items():
        a25, a50 = r["tau_0.25"], r["tau_0.5"]
        line = f"{k:26s} {r['points_per_frame']:7.0f} |          "
        for x in (a25, a50):
            line += " ".join(fmt(x[c]) for c in ("iou", "precision", "recall", "conventional_recall", "miou"))
            line += " |         "
        print(line.rstrip(" |"))
    for k, r in report.items():
        if r["tau_0.5"]["per_class_iou"]:
            pc = r["tau_0.5"]["per_class_iou"]
            print(f"{k}: per-class IoU at 0.5 m: " + ", ".join(f"{c} {fmt(v).strip()}" for c, v in pc.items()))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"data": a.data, "seed": meta["seed"], "frames": meta["frames"], "rows": report}, f, indent=2)
    return report


if __name__ == "__main__":
    main()
