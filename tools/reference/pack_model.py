#!/usr/bin/env python3
"""Packs a student and its EDM teacher into one version-2 model file
(docs/model-format.md, "Files" and "Tensor names"):

    python3 tools/reference/pack_model.py --student RUN/cd.safetensors \
        --teacher RUN/edm.safetensors --out MODEL.safetensors

`--student` is the trainer's consistency-distilled model (`train.py cd`);
its configuration and every tensor are kept. `--teacher` is the trainer's
EDM model (`train.py edm`): its `stage2.*` tensors are the teacher and are
written as `teacher.*` (same keys after the prefix, same shapes). Both files
must hold the same configuration (stages, sigma embedding, sigmas, classes,
pre-processing) and the same Stage I: the teacher was trained on that Stage
I's condition. The output's configuration is version 2 with
`stage2_networks` = {student: consistency, teacher: edm} and
`sigma_embed.entry` = "cpe-input"; `semradiff run --sampler edm:N` then runs
the teacher. The output is checked by loading it strictly
(`semradiff_ref.model.build`). Deterministic: the same inputs give the same
bytes.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from semradiff_ref import model as srd  # noqa: E402
from semradiff_ref import st_io  # noqa: E402
from train import read_model_file  # noqa: E402

# Configuration keys that must agree between student and teacher.
SAME = ("classes", "stage1", "stage2", "sigma", "preprocess")


def sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def pack(student_cfg: dict, student_sd: dict, teacher_cfg: dict, teacher_sd: dict):
    """(v2 configuration, tensors) of the packed model; SystemExit naming
    what differs."""
    try:
        nets = srd.stage2_networks(student_cfg)
        srd.stage2_networks(teacher_cfg)
        srd.sigma_embed_entry(student_cfg)
    except ValueError as e:
        raise SystemExit(f"configuration: {e}")
    if nets["teacher"] is not None or any(k.startswith("teacher.") for k in student_sd):
        raise SystemExit("--student already holds a teacher")
    if nets["student"] != "consistency":
        raise SystemExit(f"--student's network is {nets['student']!r}-preconditioned, not a consistency student")
    for key in SAME:
        if student_cfg.get(key) != teacher_cfg.get(key):
            raise SystemExit(f"--student and --teacher differ in `{key}` (one configuration for both networks)")
    for key in ("dim", "hidden"):
        if student_cfg["sigma_embed"][key] != teacher_cfg["sigma_embed"][key]:
            raise SystemExit(f"--student and --teacher differ in `sigma_embed.{key}`")
    s1 = sorted(k for k in student_sd if k.startswith("stage1."))
    if s1 != sorted(k for k in teacher_sd if k.startswith("stage1.")):
        raise SystemExit("--student and --teacher hold different Stage I keys")
    for k in s1:
        if not torch.equal(student_sd[k], teacher_sd[k]):
            raise SystemExit(f"--student and --teacher hold different Stage I weights (first: `{k}`); "
                             "the teacher must have been trained on the student's Stage I")
    out = dict(student_sd)
    for k, v in teacher_sd.items():
        if k.startswith("stage2."):
            out["teacher." + k[len("stage2."):]] = v
    cfg = srd.to_v2(student_cfg, teacher=True)
    srd.build(cfg, out)  # strict: exactly the v2 key set
    return cfg, out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--student", required=True, help="consistency model file (train.py cd)")
    p.add_argument("--teacher", required=True, help="EDM model file (train.py edm): its stage2.* are the teacher")
    p.add_argument("--out", required=True, help="the packed version-2 model file")
    a = p.parse_args(argv)
    if os.path.abspath(a.out) in (os.path.abspath(a.student), os.path.abspath(a.teacher)):
        raise SystemExit("--out is one of the inputs")
    student_cfg, student_sd = read_model_file(a.student)
    teacher_cfg, teacher_sd = read_model_file(a.teacher)
    cfg, tensors = pack(student_cfg, student_sd, teacher_cfg, teacher_sd)
    info = {"student": {"file": os.path.basename(a.student), "sha256": sha256(a.student)},
            "teacher": {"file": os.path.basename(a.teacher), "sha256": sha256(a.teacher)}}
    meta = {"semradiff.model": json.dumps(cfg, sort_keys=True),
            "semradiff.tool": "tools/reference/pack_model.py",
            "semradiff.pack": json.dumps(info, sort_keys=True)}
    tmp = a.out + ".partial"
    st_io.save(tensors, tmp, meta)
    os.replace(tmp, a.out)
    n = sum(1 for k in tensors if k.startswith("teacher."))
    print(f"{a.out}: version 2, {len(tensors)} tensors ({n} teacher.*), student {a.student}, teacher {a.teacher}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
