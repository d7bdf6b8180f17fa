"""Deterministic generated weights, exactly as ../GENERATED_WEIGHTS.md.

All integer arithmetic is numpy uint64 with wrap-around; all value
arithmetic is float32 (one rounding per operation).
"""
from __future__ import annotations

import math

import numpy as np
import torch

M64 = (1 << 64) - 1
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MUL1 = np.uint64(0xBF58476D1CE4E5B9)
_MUL2 = np.uint64(0x94D049BB133111EB)


def splitmix64(x: np.ndarray) -> np.ndarray:
    """Vectorised splitmix64 finaliser on a uint64 array (wrap-around)."""
    x = np.asarray(x, dtype=np.uint64)
    with np.errstate(over="ignore"):
        z = x + _GOLDEN
        z = (z ^ (z >> np.uint64(30))) * _MUL1
        z = (z ^ (z >> np.uint64(27))) * _MUL2
        return z ^ (z >> np.uint64(31))


def fnv1a64(name: str) -> int:
    h = 0xCBF29CE484222325
    for b in name.encode("utf-8"):
        h = ((h ^ b) * 0x100000001B3) & M64
    return h


def name_key(name: str, seed: int) -> np.uint64:
    s = int(splitmix64(np.array([seed & M64], dtype=np.uint64))[0])
    return np.uint64(fnv1a64(name) ^ s)


def raw_k(name: str, seed: int, numel: int) -> np.ndarray:
    """k_i = splitmix64(key + i) >> 40, as uint64 (24-bit values)."""
    key = name_key(name, seed)
    with np.errstate(over="ignore"):
        idx = key + np.arange(numel, dtype=np.uint64)
    return splitmix64(idx) >> np.uint64(40)


def rule_of(name: str, shape, sibling_weight_ndim: int | None) -> str:
    if name.endswith(".running_var"):
        return "running_var"
    if name.endswith(".running_mean"):
        return "running_mean"
    if name.endswith(".num_batches_tracked"):
        return "absent"
    if name.endswith(".weight") and len(shape) == 1:
        return "norm_weight"
    if name.endswith(".bias"):
        if sibling_weight_ndim == 1:
            return "norm_bias"
        return "bias"
    if name.endswith(".weight") and len(shape) in (2, 5):
        return "fan_in_weight"
    raise ValueError(f"no generation rule for {name} {tuple(shape)}")


def generate_tensor(name: str, shape, seed: int, sibling_weight_ndim: int | None = None) -> np.ndarray:
    shape = tuple(int(s) for s in shape)
    numel = int(np.prod(shape)) if shape else 1
    rule = rule_of(name, shape, sibling_weight_ndim)
    if rule == "absent":
        raise ValueError(f"{name} is not generated")
    k = raw_k(name, seed, numel)
    f = np.float32
    u = k.astype(np.float32) / f(16777216.0)                       # k / 2^24, exact
    v = (k.astype(np.int64) - (1 << 23)).astype(np.float32) / f(8388608.0)  # exact
    if rule == "running_var":
        out = f(0.5) + u
    elif rule == "running_mean":
        out = f(0.2) * v
    elif rule == "norm_weight":
        out = f(1.0) + f(0.1) * v
    elif rule == "norm_bias":
        out = f(0.1) * v
    elif rule == "bias":
        out = f(0.05) * v
    else:
        fan_in = numel // shape[0]
        s = f(1.0 / math.sqrt(fan_in))  # f64 1/sqrt, rounded to f32 once
        out = s * v
    out = np.asarray(out, dtype=np.float32)
    assert out.dtype == np.float32
    return out.reshape(shape)


def generate_state_dict(shapes: dict, seed: int, name_prefix: str = "") -> dict:
    """shapes: {key: shape} (the PTv3 module's own keys, no prefix).

    The hashed name is name_prefix + key (default: no prefix, see README).
    Returns {key: float32 torch tensor}.
    """
    out = {}
    for key, shape in shapes.items():
        if key.endswith(".num_batches_tracked"):
            continue
        sib = None
        if key.endswith(".bias"):
            wkey = key[: -len(".bias")] + ".weight"
            if wkey in shapes:
                sib = len(tuple(shapes[wkey]))
        arr = generate_tensor(name_prefix + key, shape, seed, sib)
        out[key] = torch.from_numpy(arr.copy())
    return out


def f32_hex(x) -> str:
    return "0x%08x" % int(np.array([x], dtype=np.float32).view(np.uint32)[0])
