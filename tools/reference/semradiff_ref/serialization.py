"""Space-filling-curve codes of PTv3 (ptv3.md, "Serialization").

All codes are int64 tensors (at most 48 bits used, depth <= 16).
No batch bits are added (batch index 0).
"""
from __future__ import annotations

import torch

ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")
MAX_DEPTH = 16


def depth_of(grid_coord: torch.Tensor) -> int:
    """Bit length of the largest single coordinate value (bit length of 0 is 0)."""
    if grid_coord.numel() == 0:
        return 0
    if int(grid_coord.min()) < 0:
        raise ValueError("grid_coord must be non-negative")
    d = int(grid_coord.max()).bit_length()
    if d > MAX_DEPTH:
        raise ValueError(f"serialization depth {d} > {MAX_DEPTH}")
    return d


def _columns(grid_coord: torch.Tensor, swap_xy: bool):
    g = grid_coord.to(torch.int64)
    x, y, z = g[:, 0], g[:, 1], g[:, 2]
    if swap_xy:
        x, y = y, x
    return [x.clone(), y.clone(), z.clone()]


def morton(grid_coord: torch.Tensor, depth: int, swap_xy: bool = False) -> torch.Tensor:
    """Bit i of col0 -> code bit 3i+2, col1 -> 3i+1, col2 -> 3i, for i < depth."""
    x, y, z = _columns(grid_coord, swap_xy)
    code = torch.zeros_like(x)
    for i in range(depth):
        code |= ((x >> i) & 1) << (3 * i + 2)
        code |= ((y >> i) & 1) << (3 * i + 1)
        code |= ((z >> i) & 1) << (3 * i)
    return code


def hilbert(grid_coord: torch.Tensor, depth: int, swap_xy: bool = False) -> torch.Tensor:
    """3-D Hilbert index, Skilling's transpose procedure exactly as ptv3.md spells it."""
    X = _columns(grid_coord, swap_xy)
    d = depth
    # Step 1: "bit" counts from the most significant bit (integer bit position d-1-bit).
    for bit in range(d):
        pos = d - 1 - bit
        lower = (1 << pos) - 1  # mask of the bits below this one: b[.][bit+1..]
        for dim in range(3):
            is_one = ((X[dim] >> pos) & 1).bool()
            # if 1: flip the lower bits of axis 0
            flipped0 = X[0] ^ lower
            # else: exchange the lower bits of axis 0 and axis dim
            t = (X[0] ^ X[dim]) & lower
            swapped0 = X[0] ^ t
            swappedd = X[dim] ^ t
            new0 = torch.where(is_one, flipped0, swapped0)
            if dim != 0:
                X[dim] = torch.where(is_one, X[dim], swappedd)
            X[0] = new0
    # Step 2: interleave, most significant first: b[0][0], b[1][0], b[2][0], b[0][1], ...
    # bit at integer position i of axis dim goes to code bit 3i + (2 - dim).
    gray = torch.zeros_like(X[0])
    for i in range(d):
        for dim in range(3):
            gray |= ((X[dim] >> i) & 1) << (3 * i + (2 - dim))
    # Step 3: Gray decode: output bit k (MSB-first) = XOR of input bits 0..=k (MSB-first),
    # i.e. a prefix XOR from the top: b = g ^ (g >> 1) ^ (g >> 2) ^ ...
    code = gray.clone()
    shift = 1
    while shift < 3 * max(d, 1):
        code ^= code >> shift
        shift <<= 1
    # Step 4: low 3d bits (the prefix XOR never sets bits above 3d).
    return code


def encode(grid_coord: torch.Tensor, depth: int, order: str) -> torch.Tensor:
    if order == "z":
        return morton(grid_coord, depth, False)
    if order == "z-trans":
        return morton(grid_coord, depth, True)
    if order == "hilbert":
        return hilbert(grid_coord, depth, False)
    if order == "hilbert-trans":
        return hilbert(grid_coord, depth, True)
    raise ValueError(f"unknown order {order!r}")


def serialize(grid_coord: torch.Tensor, orders, depth: int | None = None):
    """Returns (depth, codes [K,N] int64, order [K,N], inverse [K,N]).

    order[k] = argsort of code k; inverse[k] = rank of each point in order k.
    """
    if depth is None:
        depth = depth_of(grid_coord)
    codes = torch.stack([encode(grid_coord, depth, o) for o in orders])
    order, inverse = orders_from_codes(codes)
    return depth, codes, order, inverse


def orders_from_codes(codes: torch.Tensor):
    K, N = codes.shape
    for k in range(K):
        if torch.unique(codes[k]).numel() != N:
            raise ValueError("serialization codes are not unique (duplicate voxels?)")
    order = torch.argsort(codes, dim=1, stable=True)
    inverse = torch.empty_like(order)
    ar = torch.arange(N, dtype=order.dtype).expand(K, N)
    inverse.scatter_(1, order, ar)
    return order, inverse
