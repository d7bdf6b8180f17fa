"""Deterministic safetensors writer (sorted header keys, byte-for-byte
reproducible; the safetensors library orders `__metadata__` randomly)."""
from __future__ import annotations

import json

import numpy as np
import torch

_DT = {torch.float32: ("F32", np.float32), torch.int32: ("I32", np.int32),
       torch.int64: ("I64", np.int64), torch.float64: ("F64", np.float64)}


def save(tensors: dict, path: str, metadata: dict | None = None) -> None:
    header = {}
    blobs = []
    off = 0
    for name in sorted(tensors):
        t = tensors[name].detach().contiguous()
        code, npdt = _DT[t.dtype]
        b = np.ascontiguousarray(t.numpy(), dtype=np.dtype(npdt).newbyteorder("<")).tobytes()
        header[name] = {"dtype": code, "shape": list(t.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in sorted(metadata.items())}
    h = json.dumps(header, sort_keys=True, separators=(",", ":")).encode("utf-8")
    h += b" " * ((8 - len(h) % 8) % 8)  # pad so that data starts 8-byte aligned
    with open(path, "wb") as fh:
        fh.write(len(h).to_bytes(8, "little"))
        fh.write(h)
        for b in blobs:
            fh.write(b)
