"""The paper's point-cloud metrics (semradiff.md "Evaluation metrics"), for
the trainer's model card: the same definitions as tools/src/eval/metrics.rs
and the pooled counts of `semradiff dataset check`.

TP = #{p in P_R : nn(p, P_L) <= tau}, FP = |P_R| - TP,
FN = #{q in P_L : nn(q, P_R) > tau}; precision TP / (TP + FP), recall (paper)
TP / (TP + FN), IoU TP / (TP + FP + FN); conventional recall = GT points
within tau / |P_L|; per class the same counts on one class of both clouds,
mIoU = mean of the per-class IoUs of the classes present in either cloud.
Counts are pooled over frames (like `dataset check`'s CFAR row); mIoU is also
reported pooled (per-class counts summed over frames). Nearest neighbours are
brute force in float64 (the clouds here are small).

Readers for the sequence format (docs/dataset.md), `semradiff run`'s binary
PLY files and the CFAR detections' bin centres are included.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

CLASS_NAMES = ["free", "ground", "tree", "pole", "wire"]


def nn_dist(q: np.ndarray, c: np.ndarray, chunk: int = 4096) -> np.ndarray | None:
    """Distance from every row of q [n,3] to its nearest row of c [m,3]; None if c is empty."""
    if len(c) == 0:
        return None
    q = np.asarray(q, dtype=np.float64)
    c = np.asarray(c, dtype=np.float64)
    out = np.empty(len(q))
    cc = (c * c).sum(1)
    for s in range(0, len(q), chunk):
        a = q[s:s + chunk]
        d2 = (a * a).sum(1)[:, None] - 2.0 * a @ c.T + cc[None, :]
        j = d2.argmin(1)
        out[s:s + chunk] = np.sqrt(((a - c[j]) ** 2).sum(1))
    return out


def counts(pred: np.ndarray, gt: np.ndarray, tau: float) -> np.ndarray:
    """[TP, FP, FN, covered GT, |GT|] of one cloud pair."""
    to_gt = nn_dist(pred, gt)
    to_pred = nn_dist(gt, pred)
    tp = 0 if to_gt is None else int((to_gt <= tau).sum())
    fp = len(pred) - tp
    far = len(gt) if to_pred is None else int((to_pred > tau).sum())
    return np.array([tp, fp, far, len(gt) - far, len(gt)], dtype=np.int64)


def scores(c: np.ndarray) -> dict:
    tp, fp, fn, cov, n = (int(v) for v in c)
    r = (lambda a, b: a / b if b else None)
    return {"tp": tp, "fp": fp, "fn": fn, "iou": r(tp, tp + fp + fn), "precision": r(tp, tp + fp),
            "recall": r(tp, tp + fn), "conventional_recall": r(cov, n)}


class Pooled:
    """Counts pooled over frames, overall and per class 1..4."""

    def __init__(self, taus=(0.25, 0.5)):
        self.taus = tuple(taus)
        self.all = {t: np.zeros(5, np.int64) for t in self.taus}
        self.cls = {t: np.zeros((5, 5), np.int64) for t in self.taus}
        self.present = np.zeros(5, bool)
        self.frames = 0
        self.points = 0

    def add(self, pred, pred_label, gt, gt_label):
        pred = np.asarray(pred, np.float32).reshape(-1, 3)
        gt = np.asarray(gt, np.float32).reshape(-1, 3)
        self.frames += 1
        self.points += len(pred)
        for t in self.taus:
            self.all[t] += counts(pred, gt, t)
            if pred_label is None:
                continue
            for c in range(1, 5):
                p, g = pred[np.asarray(pred_label) == c], gt[np.asarray(gt_label) == c]
                if len(p) or len(g):
                    self.present[c] = True
                    self.cls[t][c] += counts(p, g, t)

    def report(self) -> dict:
        out = {"frames": self.frames, "points_per_frame": self.points / max(1, self.frames)}
        for t in self.taus:
            row = scores(self.all[t])
            per = {}
            for c in range(1, 5):
                if self.present[c]:
                    per[CLASS_NAMES[c]] = scores(self.cls[t][c])["iou"]
            vals = [v for v in per.values() if v is not None]
            row["per_class_iou"] = per
            row["miou"] = sum(vals) / len(vals) if vals else None
            out[f"tau_{t}"] = row
        return out


# ----------------------------------------------------------------------------
# Readers
# ----------------------------------------------------------------------------


def read_safetensors(path: str) -> tuple[dict, dict]:
    """(tensors as numpy, metadata) without torch."""
    with open(path, "rb") as f:
        raw = f.read()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    meta = header.pop("__metadata__", {}) or {}
    dt = {"F32": np.float32, "F16": np.float16, "U8": np.uint8, "U32": np.uint32, "I32": np.int32,
          "I64": np.int64}
    out = {}
    base = 8 + n
    for k, v in header.items():
        a, b = v["data_offsets"]
        out[k] = np.frombuffer(raw[base + a:base + b], dtype=dt[v["dtype"]]).reshape(v["shape"])
    return out, meta


def read_ply(path: str) -> tuple[np.ndarray, np.ndarray]:
    """`semradiff run`'s binary little-endian PLY: (xyz [N,3] f32, label [N] u8)."""
    with open(path, "rb") as f:
        raw = f.read()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    head = raw[:end].decode("ascii").splitlines()
    n = 0
    props = []
    size = {"float": 4, "float32": 4, "uchar": 1, "uint8": 1, "int": 4, "uint": 4, "double": 8}
    kind = {"float": "<f4", "float32": "<f4", "uchar": "u1", "uint8": "u1", "int": "<i4", "uint": "<u4",
            "double": "<f8"}
    for line in head:
        w = line.split()
        if w[:2] == ["element", "vertex"]:
            n = int(w[2])
        elif w and w[0] == "property":
            props.append((w[2], kind[w[1]]))
        if w and w[0] == "format" and w[1] != "binary_little_endian":
            raise ValueError(f"{path}: only binary_little_endian PLY is read here")
    rec = np.frombuffer(raw[end:], dtype=np.dtype(props), count=n)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float32)
    return xyz, rec["label"].astype(np.uint8) if "label" in rec.dtype.names else None


def _axis_centres(ax: dict, key_min: str, key_max: str, deg: bool) -> np.ndarray:
    n = int(ax["bins"])
    lo, hi = float(ax[key_min]), float(ax[key_max])
    i = np.arange(n) + 0.5
    if not deg:
        return lo + i * (hi - lo) / n
    if ax.get("spacing", "uniform_angle") == "uniform_angle":
        return np.radians(lo + i * (hi - lo) / n)
    s0, s1 = math.sin(math.radians(lo)), math.sin(math.radians(hi))
    return np.arcsin(s0 + i * (s1 - s0) / n)


def detection_points(sequence_json: dict, flat: np.ndarray) -> np.ndarray:
    """Bin centres (radar frame, metres) of flat cube indices (docs/dataset.md)."""
    s = sequence_json["config"]["sensor"]
    r = _axis_centres(s["range"], "min_m", "max_m", False)
    el = _axis_centres(s["elevation"], "min_deg", "max_deg", True)
    az = _axis_centres(s["azimuth"], "min_deg", "max_deg", True)
    E, A = len(el), len(az)
    flat = np.asarray(flat, dtype=np.int64)
    ri, ei, ai = flat // (E * A), (flat // A) % E, flat % A
    rr, ee, aa = r[ri], el[ei], az[ai]
    return np.stack([rr * np.cos(ee) * np.cos(aa), rr * np.cos(ee) * np.sin(aa), rr * np.sin(ee)], 1).astype(np.float32)


def sequence_frames(seq_dir: str):
    """Yields (index, tensors) of a sequence directory's frames."""
    with open(os.path.join(seq_dir, "sequence.json")) as f:
        meta = json.load(f)
    for i, name in enumerate(meta["frame_files"]):
        t, _ = read_safetensors(os.path.join(seq_dir, name))
        yield i, t


def voxel_centres(idx: np.ndarray, preprocess: dict) -> np.ndarray:
    g = preprocess["grid"]
    lo = np.array(g["min"], np.float32)
    vs = ((np.array(g["max"], np.float32) - lo) / np.array(g["dims"], np.float32)).astype(np.float32)
    return (lo + (np.asarray(idx).astype(np.float32) + np.float32(0.5)) * vs).astype(np.float32)
