#!/usr/bin/env python3
"""Self-tests of the PyTorch PTv3 reference.

    python3 -m pytest tools/reference/test_reference.py -q
    python3 tools/reference/test_reference.py          # same, without pytest

Every input is inside the repository (the reference serialization codes are
runtime/tests/data/serialization.json; provenance in docs/spec/README.md).
"""
from __future__ import annotations

import itertools
import json
import math
import os
import struct
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

from semradiff_ref import generated_weights as gw  # noqa: E402
from semradiff_ref import libm32  # noqa: E402
from semradiff_ref import model as srd  # noqa: E402
from semradiff_ref import ptv3  # noqa: E402
from semradiff_ref import serialization as ser  # noqa: E402

torch.set_num_threads(1)


def vectors_path() -> Path:
    return REPO / "runtime" / "tests" / "data" / "serialization.json"


def _raises(fn, exc=Exception):
    try:
        fn()
    except exc:
        return True
    return False


# ----------------------------------------------------------------------------
# Serialization
# ----------------------------------------------------------------------------

_ORDER_FIELDS = [("z", "z"), ("z-trans", "z_trans"), ("hilbert", "hilbert"), ("hilbert-trans", "hilbert_trans")]


def test_serialization_vectors():
    path = vectors_path()
    assert path.exists(), f"missing {path}"
    rows = json.loads(path.read_text())["rows"]
    assert len(rows) == 280
    # batched per depth (the vectorised path) ...
    by_depth = {}
    for r in rows:
        by_depth.setdefault(r["depth"], []).append(r)
    checked = 0
    for d, rs in by_depth.items():
        g = torch.tensor([r["coord"] for r in rs], dtype=torch.int64)
        for order, field in _ORDER_FIELDS:
            got = ser.encode(g, d, order).tolist()
            want = [r[field] for r in rs]
            assert got == want, (d, order, [(r["coord"], a, b) for r, a, b in zip(rs, got, want) if a != b][:5])
            checked += len(rs)
    # ... and one row at a time
    for r in rows:
        g = torch.tensor([r["coord"]], dtype=torch.int64)
        for order, field in _ORDER_FIELDS:
            assert int(ser.encode(g, r["depth"], order)[0]) == r[field]
    assert checked == 280 * 4


def test_depth_rule():
    t = lambda *c: torch.tensor([list(c)], dtype=torch.int64)  # noqa: E731
    assert ser.depth_of(t(0, 0, 0)) == 0
    assert ser.depth_of(t(1, 0, 0)) == 1
    assert ser.depth_of(t(0, 2, 0)) == 2
    assert ser.depth_of(t(0, 0, 3)) == 2
    assert ser.depth_of(t(149, 7, 99)) == 8
    assert ser.depth_of(t(0, 0, 65535)) == 16
    assert _raises(lambda: ser.depth_of(t(65536, 0, 0)), ValueError)


def test_hilbert_is_a_hilbert_curve():
    for d in (1, 2, 3, 4):
        n = 1 << d
        g = torch.tensor(list(itertools.product(range(n), repeat=3)), dtype=torch.int64)
        for order in ("hilbert", "hilbert-trans"):
            c = ser.encode(g, d, order)
            assert sorted(c.tolist()) == list(range(n ** 3))  # bijection onto [0, 8^d)
            path = g[torch.argsort(c)]
            steps = (path[1:] - path[:-1]).abs().sum(1)
            assert bool((steps == 1).all()), (d, order)   # consecutive codes are neighbours
            # hierarchy: the top bits are the code of the parent cell (what pooling relies on)
            if d > 1:
                parent = ser.encode(g >> 1, d - 1, order)
                assert torch.equal(c >> 3, parent), (d, order)
        for order in ("z", "z-trans"):
            c = ser.encode(g, d, order)
            assert sorted(c.tolist()) == list(range(n ** 3))
            if d > 1:
                assert torch.equal(c >> 3, ser.encode(g >> 1, d - 1, order))


def test_orders_and_inverses():
    g = _random_coords(300, (40, 30, 20), seed=3)
    depth, codes, order, inverse = ser.serialize(g, ser.ORDERS)
    assert depth == ser.depth_of(g)
    for k in range(4):
        assert bool((codes[k][order[k]][1:] > codes[k][order[k]][:-1]).all())
        assert torch.equal(order[k][inverse[k]], torch.arange(g.shape[0]))
        assert torch.equal(inverse[k][order[k]], torch.arange(g.shape[0]))


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------


def _random_coords(n, extent, seed, offset=(0, 0, 0)):
    gen = torch.Generator().manual_seed(seed)
    total = extent[0] * extent[1] * extent[2]
    flat = torch.randperm(total, generator=gen)[:n]
    x = flat // (extent[1] * extent[2])
    y = (flat // extent[2]) % extent[1]
    z = flat % extent[2]
    return torch.stack([x, y, z], 1) + torch.tensor(offset)


def _randomise(module, seed):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in itertools.chain(module.named_parameters(), module.named_buffers()):
            if name.endswith("running_var"):
                p.copy_(0.5 + torch.rand(p.shape, generator=gen))
            else:
                p.copy_(torch.randn(p.shape, generator=gen) * 0.5)
    return module


# ----------------------------------------------------------------------------
# SubMConv3d
# ----------------------------------------------------------------------------


def test_subm_conv_vs_dense():
    ext = (7, 6, 5)
    for k, cin, cout, bias, seed in [(3, 4, 5, True, 0), (5, 2, 3, False, 1), (3, 1, 2, False, 2)]:
        g = _random_coords(80, ext, seed)
        lvl = ptv3.make_level(g, ser.ORDERS)
        conv = _randomise(ptv3.SubMConv3d(cin, cout, k, bias), seed + 10)
        x = torch.randn(g.shape[0], cin, generator=torch.Generator().manual_seed(seed + 20))
        y = conv(x, lvl)
        dense = torch.zeros(1, cin, *ext)
        dense[0, :, g[:, 0], g[:, 1], g[:, 2]] = x.t()
        # conv3d is a cross-correlation: out[p] = sum_k Wd[:, :, k] in[p + k - pad];
        # with Wd[o, c, i, j, l] = W[o, i, j, l, c] and pad = k // 2 that is the
        # "plus sign, no flip" rule: W[:, i, j, l, :] . in[p + (i-c, j-c, l-c)].
        wd = conv.weight.permute(0, 4, 1, 2, 3).contiguous()
        ref = F.conv3d(dense.double(), wd.double(), conv.bias.double() if bias else None, padding=k // 2)
        ref = ref[0, :, g[:, 0], g[:, 1], g[:, 2]].t()
        assert (y.double() - ref).abs().max().item() < 1e-5, (k, cin, cout)


def test_subm_conv_spec_example():
    # ptv3.md: one-hot input at (11, 20, 30), single weight at [0, 2, 1, 1, 0] (k = 3)
    # -> an output only at (10, 20, 30).
    g = torch.tensor([[11, 20, 30], [10, 20, 30], [12, 20, 30], [11, 19, 30], [11, 20, 31]])
    x = torch.zeros(5, 1)
    x[0, 0] = 1.0
    conv = ptv3.SubMConv3d(1, 1, 3, bias=False)
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[0, 2, 1, 1, 0] = 1.0
    y = conv(x, ptv3.make_level(g, ser.ORDERS))
    assert y[:, 0].tolist() == [0.0, 1.0, 0.0, 0.0, 0.0]


# ----------------------------------------------------------------------------
# Attention
# ----------------------------------------------------------------------------


def _naive_attention(x, attn, level):
    """Per point: find its patch per ptv3.md, attend inside it, head by head."""
    n, c = x.shape
    h, d, P = attn.h, c // attn.h, attn.patch
    x = x.double()
    wqkv, bqkv = attn.qkv.weight.double(), attn.qkv.bias.double()
    qkv = x @ wqkv.t() + bqkv
    order = level.order[attn.order_index % level.order.shape[0]].tolist()
    out = torch.zeros(n, c, dtype=torch.float64)
    nfull = n // P
    for pos, point in enumerate(order):
        if n <= P:
            members = order
        elif pos < nfull * P:
            b = pos // P
            members = order[b * P:(b + 1) * P]
        else:
            members = order[n - P:]
        for hh in range(h):
            q = qkv[point, 0 * c + hh * d: 0 * c + (hh + 1) * d] * attn.scale
            ks = qkv[members, 1 * c + hh * d: 1 * c + (hh + 1) * d]
            vs = qkv[members, 2 * c + hh * d: 2 * c + (hh + 1) * d]
            w = torch.softmax(ks @ q, 0)
            out[point, hh * d:(hh + 1) * d] = w @ vs
    return out @ attn.proj.weight.double().t() + attn.proj.bias.double()


def test_attention_vs_naive():
    cases = [  # (n, P, C, H, order index)
        (50, 64, 16, 2, 0),    # n <= P: one patch
        (64, 64, 8, 1, 1),     # n == P
        (128, 64, 16, 4, 2),   # n = 2P exactly
        (200, 64, 16, 2, 3),   # r = 8: overlapping last patch
        (131, 32, 12, 3, 2),   # r = 3
    ]
    for i, (n, P, C, H, oi) in enumerate(cases):
        g = _random_coords(n, (12, 11, 10), seed=100 + i)
        lvl = ptv3.make_level(g, ser.ORDERS)
        attn = _randomise(ptv3.SerializedAttention(C, H, P, oi), 200 + i)
        x = torch.randn(n, C, generator=torch.Generator().manual_seed(300 + i))
        with torch.no_grad():
            y = attn(x, lvl)
        ref = _naive_attention(x, attn, lvl)
        err = (y.double() - ref).abs().max().item()
        assert err < 1e-5, (n, P, err)


def test_patch_index():
    idx, take = ptv3.patch_index(10, 4)
    assert idx.tolist() == [[0, 1, 2, 3], [4, 5, 6, 7], [6, 7, 8, 9]]
    o = torch.arange(12).reshape(3, 4, 1).float()
    assert take(o)[:, 0].tolist() == [0, 1, 2, 3, 4, 5, 6, 7, 10, 11]
    idx, take = ptv3.patch_index(3, 4)
    assert idx.tolist() == [[0, 1, 2]]
    idx, _ = ptv3.patch_index(8, 4)
    assert idx.tolist() == [[0, 1, 2, 3], [4, 5, 6, 7]]


# ----------------------------------------------------------------------------
# Pooling / unpooling
# ----------------------------------------------------------------------------


def test_pooling_vs_dict_grouping():
    for stride, seed, ext in [(2, 0, (20, 18, 16)), (4, 1, (20, 18, 16)), (2, 2, (3, 3, 3))]:
        g = _random_coords(min(400, ext[0] * ext[1] * ext[2] // 2), ext, seed, offset=(1, 0, 2))
        lvl = ptv3.make_level(g, ser.ORDERS)
        pool = _randomise(ptv3.SerializedPooling(6, 5, stride), 40 + seed)
        x = torch.randn(g.shape[0], 6, generator=torch.Generator().manual_seed(seed))
        with torch.no_grad():
            y, nl, cluster = pool(x, lvl)
            h = pool.proj(x)
        p = (stride - 1).bit_length()
        if p > lvl.depth:
            p = 0
        groups = {}
        for i in range(g.shape[0]):
            groups.setdefault(int(lvl.codes[0, i]) >> (3 * p), []).append(i)
        keys = sorted(groups)
        assert y.shape[0] == len(keys) == nl.n
        for ci, key in enumerate(keys):
            members = groups[key]
            assert all(int(cluster[m]) == ci for m in members)
            assert len({tuple((g[m] >> p).tolist()) for m in members}) == 1
            assert nl.grid_coord[ci].tolist() == (g[members[0]] >> p).tolist()
            mx = h[members].max(0).values
            bn = pool.norm[0]
            want = F.gelu((mx - bn.running_mean) / torch.sqrt(bn.running_var + 1e-3) * bn.weight + bn.bias)
            assert (y[ci] - want).abs().max().item() < 1e-5
            for k in range(4):
                assert int(nl.codes[k, ci]) == int(lvl.codes[k, members[0]]) >> (3 * p)
        assert nl.depth == lvl.depth - p
        # new orders are argsorts of the new codes
        for k in range(4):
            assert bool((nl.codes[k][nl.order[k]][1:] > nl.codes[k][nl.order[k]][:-1]).all())
        # the grouping by shifted code equals grouping by grid_coord >> p
        assert len({tuple(r) for r in (g >> p).tolist()}) == len(keys)


def test_pooling_depth_guard():
    # stride 4 (p = 2) on a cloud of depth 1: p > depth, so p = 0 (identity grouping)
    g = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 1], [0, 1, 0]])
    lvl = ptv3.make_level(g, ser.ORDERS)
    assert lvl.depth == 1
    pool = _randomise(ptv3.SerializedPooling(3, 3, 4), 5)
    with torch.no_grad():
        y, nl, cluster = pool(torch.randn(4, 3), lvl)
    assert nl.n == 4 and nl.depth == 1
    assert sorted(cluster.tolist()) == [0, 1, 2, 3]


def test_unpooling_formula():
    up = _randomise(ptv3.SerializedUnpooling(6, 4, 5), 9)
    x = torch.randn(3, 6)
    skip = torch.randn(7, 4)
    cluster = torch.tensor([0, 2, 1, 1, 0, 2, 2])
    with torch.no_grad():
        y = up(x, skip, cluster)

        def lbg(lin, bn, t):
            t = lin(t)
            return F.gelu((t - bn.running_mean) / torch.sqrt(bn.running_var + 1e-3) * bn.weight + bn.bias)
        a = lbg(up.proj_skip[0], up.proj_skip[1], skip)
        b = lbg(up.proj[0], up.proj[1], x)
    for i in range(7):
        assert (y[i] - (a[i] + b[int(cluster[i])])).abs().max().item() < 1e-5


# ----------------------------------------------------------------------------
# Generated weights
# ----------------------------------------------------------------------------

_M64 = (1 << 64) - 1


def _scalar_element(name, shape, index, seed):
    """Independent scalar implementation of GENERATED_WEIGHTS.md (Python ints,
    f32 rounding via struct; products/sums of two f32 are exact in f64)."""
    def sm(x):
        z = (x + 0x9E3779B97F4A7C15) & _M64
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
        return z ^ (z >> 31)

    def f32(x):
        return struct.unpack("<f", struct.pack("<f", x))[0]
    h = 0xCBF29CE484222325
    for b in name.encode():
        h = ((h ^ b) * 0x100000001B3) & _M64
    flat = 0
    for s, i in zip(shape, index):
        flat = flat * s + i
    k = sm(((h ^ sm(seed)) + flat) & _M64) >> 40
    u, v = k / 2 ** 24, (k - 2 ** 23) / 2 ** 23
    if name.endswith(".running_var"):
        return f32(0.5 + u)
    if name.endswith(".running_mean"):
        return f32(f32(0.2) * v)
    if name.endswith(".weight") and len(shape) == 1:
        return f32(1.0 + f32(f32(0.1) * v))
    assert name.endswith(".weight") and len(shape) in (2, 5), name
    return f32(f32(1.0 / math.sqrt(math.prod(shape[1:]))) * v)


# (name, index, float32 bits) with seed 42 -- also in tools/reference/README.md
HAND_CHECKED = [
    ("embedding.stem.conv.weight", (3, 1, 4, 1, 0), 0x3B3F48A0),
    ("enc.enc0.block0.norm1.0.weight", (5,), 0x3F68A379),
    ("embedding.stem.norm.running_var", (0,), 0x3F87E452),
]
EXTRA_CHECKED = [
    ("enc.enc1.down.norm.0.running_mean", (7,), 0x3822CCCD),
    ("enc.enc1.down.norm.0.bias", (9,), 0x3C622CCD),
    ("enc.enc2.block0.attn.qkv.bias", (100,), 0xBD1055B5),
    ("enc.enc2.block0.attn.qkv.weight", (100, 17), 0x3D02171C),
]


def _bits(x: float) -> int:
    return struct.unpack("<I", struct.pack("<f", float(x)))[0]


def test_generated_weights():
    cfg = ptv3.preset("tiny")
    shapes = ptv3.state_shapes(cfg)
    a = gw.generate_state_dict(shapes, 42)
    b = gw.generate_state_dict(shapes, 42)
    c = gw.generate_state_dict(shapes, 43)
    assert a.keys() == b.keys() == shapes.keys()
    for key in a:
        assert a[key].dtype == torch.float32 and tuple(a[key].shape) == shapes[key]
        assert torch.equal(a[key], b[key])
        assert not torch.equal(a[key], c[key])
    for name, idx, want in HAND_CHECKED + EXTRA_CHECKED:
        got = _bits(a[name][idx].item())
        assert got == want, (name, idx, hex(got), hex(want))
    for name, idx, want in HAND_CHECKED:
        assert _bits(_scalar_element(name, shapes[name], idx, 42)) == want
    # rule ranges
    for key, t in a.items():
        if key.endswith("running_var"):
            assert float(t.min()) >= 0.5 and float(t.max()) < 1.5
        elif key.endswith("running_mean"):
            assert float(t.abs().max()) <= 0.2
        elif t.ndim == 1 and key.endswith(".weight"):
            assert float((t - 1).abs().max()) <= 0.1 + 1e-7
        elif t.ndim >= 2:
            fan_in = t.numel() // t.shape[0]
            assert float(t.abs().max()) <= 1 / math.sqrt(fan_in) + 1e-7
    # raw stream check: k for the first element of the first tensor
    k = gw.raw_k("embedding.stem.conv.weight", 42, 3)
    assert k.dtype == np.uint64 and int(k.max()) < (1 << 24)


def test_tiny_state_dict_keys():
    keys = list(ptv3.state_shapes(ptv3.preset("tiny")).keys())
    for k in ["embedding.stem.conv.weight", "embedding.stem.norm.running_var",
              "enc.enc1.down.proj.weight", "enc.enc1.down.norm.0.bias",
              "enc.enc0.block0.cpe.0.weight", "enc.enc0.block0.cpe.0.bias", "enc.enc0.block0.cpe.1.weight",
              "enc.enc0.block0.cpe.2.weight", "enc.enc0.block0.norm1.0.weight", "enc.enc0.block0.attn.qkv.weight",
              "enc.enc0.block0.attn.proj.bias", "enc.enc0.block0.norm2.0.bias", "enc.enc0.block0.mlp.0.fc1.weight",
              "enc.enc0.block0.mlp.0.fc2.bias", "dec.dec1.up.proj.0.weight", "dec.dec1.up.proj.1.running_mean",
              "dec.dec0.up.proj_skip.0.weight", "dec.dec0.up.proj_skip.1.weight", "dec.dec0.block0.attn.qkv.bias"]:
        assert k in keys, k
    shapes = ptv3.state_shapes(ptv3.preset("tiny"))
    assert shapes["embedding.stem.conv.weight"] == (16, 5, 5, 5, 2)
    assert shapes["enc.enc0.block0.cpe.0.weight"] == (16, 3, 3, 3, 16)
    assert shapes["dec.dec1.up.proj.0.weight"] == (32, 64)
    assert shapes["dec.dec1.up.proj_skip.0.weight"] == (32, 32)
    assert not any("num_batches_tracked" in k for k in keys)
    readme = (HERE / "README.md").read_text()
    block = readme.split("<!-- tiny-keys:begin -->")[1].split("<!-- tiny-keys:end -->")[0]
    listed = [ln.split(" ", 1) for ln in block.splitlines() if ln and not ln.startswith("```")]
    assert [k for k, _ in listed] == keys, "README key list out of date"
    assert [json.loads(v) for _, v in listed] == [list(shapes[k]) for k in keys]


# ----------------------------------------------------------------------------
# Whole model
# ----------------------------------------------------------------------------


def _small_scene(n=400, seed=11):
    g = _random_coords(n, (40, 36, 20), seed)
    f = torch.rand(g.shape[0], 2, generator=torch.Generator().manual_seed(seed))
    f[:, 1] = (f[:, 1] > 0.7).float()
    return g, f


def test_model_permutation_equivariant():
    cfg = ptv3.preset("tiny")
    cfg = dict(cfg, enc_patch_size=[64] * 3, dec_patch_size=[64] * 2)
    m = ptv3.build(cfg, gw.generate_state_dict(ptv3.state_shapes(cfg), 5))
    g, f = _small_scene()
    y, outs = m(g, f)
    assert y.shape == (g.shape[0], 16) and bool(torch.isfinite(y).all())
    perm = torch.randperm(g.shape[0], generator=torch.Generator().manual_seed(1))
    y2, outs2 = m(g[perm], f[perm])
    assert (y2 - y[perm]).abs().max().item() < 1e-5
    for key in outs:
        if key.endswith("grid_coord"):
            continue
        if outs[key].shape[0] == g.shape[0]:
            assert (outs2[key] - outs[key][perm]).abs().max().item() < 1e-5, key
        else:  # pooled levels are in cluster order, independent of the input order
            assert (outs2[key] - outs[key]).abs().max().item() < 1e-5, key
    # stage rows align with stage grid_coords
    assert torch.equal(outs["enc0.grid_coord"], g) and torch.equal(outs["dec0.grid_coord"], g)
    assert torch.equal(outs["enc1.grid_coord"], outs["dec1.grid_coord"])
    assert torch.equal(outs["dec0.feat"], y)


def test_model_rejects_duplicates():
    cfg = ptv3.preset("tiny")
    m = ptv3.build(cfg, gw.generate_state_dict(ptv3.state_shapes(cfg), 5))
    g = torch.tensor([[1, 2, 3], [1, 2, 3], [0, 0, 0]])
    assert _raises(lambda: m(g, torch.zeros(3, 2)), ValueError)


def test_model_blocks_compose():
    """Recompute the tiny forward from the building blocks by hand."""
    cfg = ptv3.preset("tiny")
    cfg = dict(cfg, enc_patch_size=[64] * 3, dec_patch_size=[64] * 2)
    m = ptv3.build(cfg, gw.generate_state_dict(ptv3.state_shapes(cfg), 6))
    g, f = _small_scene(300, 12)
    y, outs = m(g, f)
    with torch.no_grad():
        l0 = ptv3.make_level(g, cfg["order"])
        st = m.embedding.stem
        x = F.gelu(st.norm(st.conv(f, l0)))
        assert torch.equal(x, outs["embedding.feat"])
        e0 = m.enc.enc0.block0(x, l0)
        x1, l1, c1 = m.enc.enc1.down(e0, l0)
        e1 = m.enc.enc1.block0(x1, l1)
        x2, l2, c2 = m.enc.enc2.down(e1, l1)
        e2 = m.enc.enc2.block0(x2, l2)
        d1 = m.dec.dec1.block0(m.dec.dec1.up(e2, e1, c2), l1)
        d0 = m.dec.dec0.block0(m.dec.dec0.up(d1, e0, c1), l0)
    for a, b in [(e0, "enc0"), (e1, "enc1"), (e2, "enc2"), (d1, "dec1"), (d0, "dec0")]:
        assert torch.equal(a, outs[b + ".feat"]), b
    assert torch.equal(d0, y)
    # Pointcept mode: the first block after an unpooling convolves only the skip branch
    mp = ptv3.build(cfg, dict(m.state_dict()), cpe_after_unpool="skip")
    yp, outsp = mp(g, f)
    with torch.no_grad():
        u1, a1 = m.dec.dec1.up(e2, e1, c2, return_skip_branch=True)
        d1p = m.dec.dec1.block0(u1, l1, a1)
        u0, a0 = m.dec.dec0.up(d1p, e0, c1, return_skip_branch=True)
        d0p = m.dec.dec0.block0(u0, l0, a0)
    assert torch.equal(outsp["enc2.feat"], e2)
    assert torch.equal(outsp["dec1.feat"], d1p) and torch.equal(yp, d0p)
    assert (yp - y).abs().max().item() > 1e-3  # the two modes really differ


# The goldens' float tensors are reproduced within this fraction of their
# largest magnitude. torch's CPU kernels (oneDNN / MKL GEMM, its exp and
# reductions) pick code paths by the CPU's ISA, so a golden written on an
# AVX-512 machine and re-computed on an AVX2-only one differs in the last
# bits (measured 2026-12-25, AVX-512 goldens on an AMD Zen 2, same torch
# 2.15.0: at most 9e-7 of max|x| for one network pass, 1.4e-5 after the
# three-step EDM sampler's six passes). Integer tensors (indices, counts,
# labels, keeps) and every metadata field but the float `min_top2_gap` stay
# exact: a float difference that flipped a threshold would show there.
GOLDEN_REL_TOL = 3e-5


def _assert_reproduces(got, want, what):
    """`got` equals `want` exactly (integers) or within GOLDEN_REL_TOL (floats)."""
    assert got.dtype == want.dtype and got.shape == want.shape, (what, got.dtype, want.dtype, got.shape, want.shape)
    if not got.dtype.is_floating_point or torch.equal(got, want):
        assert torch.equal(got, want), what
        return
    scale = max(1.0, want.abs().max().item())
    worst = (got - want).abs().max().item()
    assert worst <= GOLDEN_REL_TOL * scale, (what, worst, scale)


def test_golden_tolerance_is_tight():
    """The tolerance helper refuses a real change: one value off by 1e-4 of
    the scale, a NaN, a flipped integer."""
    want = torch.linspace(-2.0, 2.0, 64)
    _assert_reproduces(want + 1e-7, want, "tiny")
    off = want.clone()
    off[5] += 2e-4
    assert _raises(lambda: _assert_reproduces(off, want, "off"), AssertionError)
    nan = want.clone()
    nan[0] = float("nan")
    assert _raises(lambda: _assert_reproduces(nan, want, "nan"), AssertionError)
    ints = torch.arange(10)
    flipped = ints.clone()
    flipped[3] = 4
    assert _raises(lambda: _assert_reproduces(flipped, ints, "int"), AssertionError)


def test_goldens_reproduce():
    """The committed goldens are what the reference computes now (integers
    bit for bit, floats within GOLDEN_REL_TOL: see there)."""
    from safetensors.torch import load_file
    from safetensors import safe_open
    gdir = REPO / "tests" / "golden"
    if not (gdir / "ptv3_tiny_io.safetensors").exists():
        print("  (no goldens yet, skipped)")
        return
    w = load_file(str(gdir / "ptv3_tiny_weights.safetensors"))
    with safe_open(str(gdir / "ptv3_tiny_weights.safetensors"), "pt") as fh:
        meta_w = fh.metadata()
    cfg = json.loads(meta_w["config"])
    sd = {k[len("backbone."):]: v for k, v in w.items()}
    gen = gw.generate_state_dict(ptv3.state_shapes(cfg), int(meta_w["seed"]))
    assert sd.keys() == gen.keys() and all(torch.equal(sd[k], gen[k]) for k in sd)
    for fname in ("ptv3_tiny_io.safetensors", "ptv3_oursm_io.safetensors", "ptv3_orders_io.safetensors"):
        t = load_file(str(gdir / fname))
        with safe_open(str(gdir / fname), "pt") as fh:
            meta = fh.metadata()
        cfg = json.loads(meta["config"])
        sd = gw.generate_state_dict(ptv3.state_shapes(cfg), int(meta["seed"]))
        mode = meta.get("cpe_after_unpool", "sum")
        y, outs = ptv3.build(cfg, sd, cpe_after_unpool=mode)(t["grid_coord"].long(), t["feat"])
        _assert_reproduces(y, t["out.feat"], fname)
        for k, v in outs.items():
            ref = t["out." + k]
            _assert_reproduces(v.to(ref.dtype), ref, (fname, k))


# ----------------------------------------------------------------------------
# Sem-RaDiff full model (semradiff_ref/model.py, docs/model-format.md)
# ----------------------------------------------------------------------------


def _doc_table_keys(preset: str):
    """Expands the tensor table of docs/model-format.md for a preset:
    {full key: shape}. None if the doc is absent."""
    import re
    path = REPO / "docs" / "model-format.md"
    if not path.exists():
        return None
    cfg = srd.model_config(preset)
    S = cfg["classes"]
    E, T = cfg["sigma_embed"]["dim"], cfg["sigma_embed"]["hidden"]
    out = {}
    rows = [ln for ln in path.read_text().split("## Tensor names")[1].split("\n## ")[0].splitlines()
            if ln.startswith("| `stage")]
    assert len(rows) == 8, rows
    for ln in rows:
        cols = [c.strip() for c in ln.strip("|").split("|")]
        keys = re.findall(r"`([^`]+)`", cols[0])
        shapes = re.findall(r"`\[([^\]]*)\]`", cols[1])
        stage = keys[0].split(".", 1)[0]
        bcfg = dict(cfg[stage])
        bcfg.pop("decoder_cpe")
        c0 = bcfg["dec_channels"][0]
        if keys[0].endswith("<ptv3 key>"):
            for k, shp in ptv3.state_shapes(bcfg).items():
                out[f"{stage}.backbone.{k}"] = tuple(shp)
            continue
        base = keys[0].rsplit(".", 1)[0]
        full = [keys[0]] + [base + k for k in keys[1:]]
        if "<block>" in keys[0]:
            blocks = sorted({re.match(r"((?:enc\.enc|dec\.dec)\d+\.block\d+)\.", k).group(1)
                             for k in ptv3.state_shapes(bcfg) if ".block" in k})
            assert len(blocks) == sum(bcfg["enc_depths"]) + sum(bcfg["dec_depths"])
            for b in blocks:
                C = ptv3.state_shapes(bcfg)[f"{b}.norm1.0.weight"][0]
                env = {"S": S, "C0": c0, "E": E, "T": T, "C": C}
                for k, shp in zip(full, shapes):
                    out[k.replace("<block>", b)] = tuple(eval(f"[{shp}]", {}, env))  # noqa: S307 (our own doc)
            continue
        env = {"S": S, "C0": c0, "E": E, "T": T}
        for k, shp in zip(full, shapes):
            out[k] = tuple(eval(f"[{shp}]", {}, env))  # noqa: S307
    return out


def test_model_state_dict_keys_match_doc():
    for preset in srd.PRESETS:
        cfg = srd.model_config(preset)
        shapes = srd.state_shapes(cfg)
        assert not any("num_batches_tracked" in k for k in shapes)
        # structure independent of the doc
        s1 = {k[len("stage1.backbone."):]: v for k, v in shapes.items() if k.startswith("stage1.backbone.")}
        assert s1 == ptv3.state_shapes(ptv3.preset(preset, 2))
        s2 = {k[len("stage2.backbone."):]: v for k, v in shapes.items()
              if k.startswith("stage2.backbone.") and ".emb_proj." not in k}
        assert s2 == ptv3.state_shapes(ptv3.preset(preset, 7))
        nblocks = sum(cfg["stage2"]["enc_depths"]) + sum(cfg["stage2"]["dec_depths"])
        assert sum(1 for k in shapes if k.endswith(".emb_proj.weight")) == nblocks
        assert shapes["stage2.sigma_embed.mlp.0.weight"] == (srd.EMBED[preset][1], srd.EMBED[preset][0])
        doc = _doc_table_keys(preset)
        if doc is None:
            print("  (docs/model-format.md absent, doc comparison skipped)")
            continue
        assert list(doc) and set(doc) == set(shapes), (set(doc) ^ set(shapes))
        for k in shapes:
            assert doc[k] == shapes[k], (preset, k, doc[k], shapes[k])
    # emb_proj only in Stage II, after the MLP (existing key order unchanged)
    keys = list(srd.state_shapes(srd.model_config("tiny")))
    assert not any(k.startswith("stage1.") and "emb_proj" in k for k in keys)
    i = keys.index("stage2.backbone.enc.enc0.block0.emb_proj.weight")
    assert keys[i - 1] == "stage2.backbone.enc.enc0.block0.mlp.0.fc2.bias"


# Full-model parameter counts (tensor values incl. BatchNorm running stats; also in README).
PARAM_COUNTS = {
    "tiny": {"stage1": 282_982, "stage2": 299_429, "total": 582_411},
    "ours-m": {"stage1": 30_294_982, "stage2": 30_792_165, "total": 61_087_147},
    "ours-l": {"stage1": 69_013_670, "stage2": 69_836_965, "total": 138_850_635},
}


def test_model_param_counts():
    for preset, want in PARAM_COUNTS.items():
        got = srd.param_count(srd.model_config(preset))
        assert {k: got[k] for k in want} == want, (preset, got)


# (full key, index, f32 bits), seed 7, tiny -- also in tools/reference/README.md
MODEL_CHECKED = [
    ("stage1.backbone.embedding.stem.conv.weight", (3, 1, 4, 1, 0), 0xBC3C9894),
    ("stage1.struct_head.bias", (0,), 0xBB4AE71A),
    ("stage1.sem_head.weight", (2, 0, 1, 2, 7), 0x3CA157AD),
    ("stage2.backbone.embedding.stem.conv.weight", (0, 0, 0, 0, 6), 0x3D045C13),
    ("stage2.backbone.enc.enc0.block0.emb_proj.weight", (3, 5), 0xBDA4BFBD),
    ("stage2.backbone.dec.dec0.block0.emb_proj.bias", (9,), 0xBD11FD4A),
    ("stage2.sigma_embed.mlp.0.weight", (31, 15), 0xBE6E7B0C),
    ("stage2.sigma_embed.mlp.2.bias", (0,), 0x3BA683A7),
    ("stage2.out_head.weight", (4, 2, 2, 2, 15), 0x3C812E0F),
    ("stage2.backbone.dec.dec1.up.proj.1.running_var", (1,), 0x3FB222AE),
]


def test_model_generated_weights():
    cfg = srd.model_config("tiny")
    shapes = srd.state_shapes(cfg)
    sd = srd.generated_state_dict(cfg, 7)
    assert sd.keys() == shapes.keys()
    for name, idx, want in MODEL_CHECKED:
        assert _bits(sd[name][idx].item()) == want, (name, hex(_bits(sd[name][idx].item())))
        if not name.endswith(".bias"):
            assert _bits(_scalar_element(name, shapes[name], idx, 7)) == want, name
    # the hashed name is the full key: Stage I's backbone differs from a standalone one
    plain = gw.generate_state_dict(ptv3.state_shapes(ptv3.preset("tiny")), 7)
    assert not torch.equal(plain["embedding.stem.conv.weight"], sd["stage1.backbone.embedding.stem.conv.weight"])
    head_b = sd["stage1.sem_head.bias"]
    assert float(head_b.abs().max()) <= 0.05  # conv-bias rule, not the norm-bias rule
    m = srd.build(cfg, sd)
    assert all(torch.equal(v, sd[k]) for k, v in m.state_dict().items())


# libm::logf / cosf / sinf (Rust libm 0.2.16): (x bits, result bits); these
# are arguments where the correctly rounded value differs from libm's.
LIBM_CHECKED = [
    ("logf", 0x36660000, 0xC1495708), ("logf", 0x3EBDACE7, 0xBF7E35EE),
    ("logf", 0x3F1D6386, 0xBEF91116), ("logf", 0x3F7FC152, 0xBA7AD6B6),
    ("cosf", 0x3CFDE660, 0x3F7FE087), ("cosf", 0x40243E23, 0xBF56CA9C),
    ("cosf", 0x40709F19, 0xBF50A1EA), ("cosf", 0x40C7F7CE, 0x3F7FD9B6),
    ("sinf", 0x3C85C22F, 0x3C85C0AA), ("sinf", 0x3FF2D751, 0x3F727BE4),
    ("sinf", 0x408CCE04, 0xBF739F2F), ("sinf", 0x40C77858, 0xBD4BABCF),
]


def _f32_of_bits(b):
    return np.array([b], dtype=np.uint32).view(np.float32)


def test_libm_ports():
    for fn, x, want in LIBM_CHECKED:
        got = int(getattr(libm32, fn)(_f32_of_bits(x)).view(np.uint32)[0])
        assert got == want, (fn, hex(x), hex(got), hex(want))
    # accuracy against float64 over the domain the runtime uses
    x = np.linspace(-7.0, 7.0, 200_001, dtype=np.float32)
    for fn, ref in [(libm32.cosf, np.cos), (libm32.sinf, np.sin)]:
        err = np.abs(fn(x).astype(np.float64) - ref(x.astype(np.float64)))
        assert err.max() < 1.2e-7, err.max()
    u = np.linspace(1e-7, 1.0, 200_001, dtype=np.float32)
    rel = np.abs(libm32.logf(u).astype(np.float64) - np.log(u.astype(np.float64)))
    assert np.all(rel <= 1.2e-7 * np.maximum(1.0, np.abs(np.log(u.astype(np.float64)))))
    assert libm32.logf(np.float32(1.0)) == 0.0
    assert _raises(lambda: libm32.logf(np.float32(0.0)), ValueError)
    assert _raises(lambda: libm32.cosf(np.float32(8.0)), ValueError)


# Noise::new(0).normal(coord, c) for c < 5, computed by runtime/src/semradiff/noise.rs
NOISE_CHECKED = (0, [[0, 0, 0], [3, 4, 5], [2097151, 2097151, 63]],
                 "bdd34f8d 3ffe1378 3ed81ed2 bf76c3b0 3e85ba84 3e002782 3fa57c92 400c3090 "
                 "bfaa85e7 3ea758c0 3d9c3e06 be297c60 3e766f35 bf5bb320 bfe5b0e4")


def test_noise():
    seed, coords, bits = NOISE_CHECKED
    got = srd.noise_normal(seed, np.array(coords), 5).view(np.uint32).ravel()
    assert [f"{v:08x}" for v in got] == bits.split()
    assert int(gw.splitmix64(np.array([0], dtype=np.uint64))[0]) == 0xE220A8397B1DCDAF
    # statistics (as noise.rs's own tests): 200 000 samples over coords and channels
    i = np.arange(200_000)
    c = np.stack([i % 97, (i // 97) % 89, i // (97 * 89)], 1)
    z = srd.noise_normal(2024, c, 5)
    x = z[i, i % 5].astype(np.float64)
    assert abs(x.mean()) < 0.01 and abs(x.var() - 1.0) < 0.015, (x.mean(), x.var())
    allz = z.astype(np.float64).ravel()
    assert abs(allz.mean()) < 0.01 and abs(allz.var() - 1.0) < 0.01
    xs = np.sort(x[:50_000])
    n = xs.size
    cdf = 0.5 * (1.0 + np.array([math.erf(v / math.sqrt(2.0)) for v in xs]))
    d = max(np.max(cdf - np.arange(n) / n), np.max(np.arange(1, n + 1) / n - cdf))
    assert d < 1.628 / math.sqrt(n), d
    # channel pairs share u1 (same radius): z0^2 + z1^2 == z2^2 + z3^2 only by chance
    r01 = z[:, 0].astype(np.float64) ** 2 + z[:, 1].astype(np.float64) ** 2
    assert np.corrcoef(r01, z[:, 2].astype(np.float64) ** 2 + z[:, 3].astype(np.float64) ** 2)[0, 1] < 0.05
    # pure function of (seed, coordinate, channel): permuting rows permutes the output
    perm = np.random.default_rng(3).permutation(len(c))[:1000]
    assert np.array_equal(srd.noise_normal(2024, c[perm], 5), z[perm])
    assert not np.array_equal(srd.noise_normal(2025, c[:100], 5), z[:100])
    # the +0.5 of open_unit rounds to even for k >= 2^23 (as Rust does): u can be 1.0
    assert srd._open_unit(np.array([(1 << 24) - 1], dtype=np.uint64) << np.uint64(40))[0] == 1.0


# precond.rs / sigma_embed.rs values computed by the Rust code: sigma ->
# (edm c_skip, c_out, c_in, c_noise, consistency c_skip, c_out, c_in, c_noise)
PRECOND_CHECKED = {
    0x42A00000: "3823d567 3efffeb8 3c4ccbc6 3f8c3990 3823d77f 3efffd15 3c4ccbc6 3f8c3990",
    0x3B03126F: "3f7ffef4 3b03122a 3fffff7a bfc6de12 3f800000 00000000 3fffff7a bfc6de12",
    0x3F000000: "3f000000 3eb504f3 3fb504f3 be317218 3f008356 3eb44b96 3fb504f3 be317218",
    0x415B3333: "3aae5a81 3effd466 3d9563bd 3f27836a 3aae6784 3effcad6 3d9563bd 3f27836a",
}
EMB16_AT_SIGMA_MAX = ("3eea4a07 3f750613 3f7f346b 3f7ff157 3f7ffef2 3f7fffed 3f7fffff 3f800000 "
                      "3f63a001 3e9450c3 3da14d21 3cad4165 3bb9edf5 3ac78497 39d61933 38e5be91")


def test_preconditioning_and_schedule():
    sig = srd.SigmaConfig()
    for sbits, want in PRECOND_CHECKED.items():
        s = _f32_of_bits(sbits)[0]
        e, c = sig.edm(s), sig.consistency(s)
        got = [e.c_skip, e.c_out, e.c_in, e.c_noise, c.c_skip, c.c_out, c.c_in, c.c_noise]
        assert [gw.f32_hex(v)[2:] for v in got] == want.split(), (hex(sbits), [gw.f32_hex(v) for v in got])
    # EDM by hand at sigma = sd = 0.5, and c_skip + c_out^2 / sd^2 = 1
    e = sig.edm(0.5)
    assert abs(e.c_skip - 0.5) < 1e-7 and abs(e.c_out - 0.3535534) < 1e-6 and abs(e.c_in - math.sqrt(2)) < 1e-6
    for s in [0.002, 0.1, 0.5, 1.0, 7.3, 80.0]:
        e = sig.edm(s)
        assert abs(float(e.c_skip) + float(e.c_out) ** 2 / 0.25 - 1.0) < 1e-6
        assert abs(float(e.c_in) - 1.0 / math.sqrt(s * s + 0.25)) < 1e-6 / math.sqrt(s * s + 0.25)
        assert abs(float(e.c_noise) - math.log(np.float32(s)) / 4) < 1e-6
    # consistency boundary condition
    c = sig.consistency(sig.sigma_min)
    assert (c.c_skip, c.c_out) == (1.0, 0.0)
    big = sig.consistency(80.0)
    assert big.c_skip < 1e-4 and abs(big.c_out - 0.5) < 1e-3
    # schedule (bits from precond.rs) and evaluation count
    assert [gw.f32_hex(v) for v in sig.edm_schedule(3)] == ["0x42a00000", "0x4020f959", "0x3b03126f", "0x00000000"]
    s40 = sig.edm_schedule(40)
    assert abs(s40[0] - 80) < 1e-4 and abs(s40[39] - 0.002) < 1e-7 and s40[40] == 0 and np.all(np.diff(s40) < 0)
    assert list(sig.edm_schedule(1)) == [80.0, 0.0]
    # sinusoidal embedding
    e = srd.sinusoidal(2.0, 8)
    assert abs(e[0] - math.cos(2)) < 1e-7 and abs(e[4] - math.sin(2)) < 1e-7
    assert abs(e[3] - 1) < 1e-7 and abs(e[7] - 2e-4) < 1e-8
    got = srd.sinusoidal(sig.consistency(80.0).c_noise, 16)
    assert " ".join(gw.f32_hex(v)[2:] for v in got) == EMB16_AT_SIGMA_MAX
    assert _raises(lambda: srd.sinusoidal(1.0, 5), ValueError)


class _Ideal:
    """Ideal network for N(mu, sd^2) data (sampler.rs's test): returns F such
    that the preconditioned output is the exact denoiser (EDM) or the exact
    probability-flow map to sigma 0 (consistency)."""

    def __init__(self, sig, consistency, mu=0.3, sd=0.5):
        self.sig, self.cons, self.mu, self.sd, self.calls = sig, consistency, mu, sd, 0

    def __call__(self, x_in, c_noise):
        self.calls += 1
        s = float(np.exp(4.0 * np.float64(c_noise)))
        c = self.sig.consistency(s) if self.cons else self.sig.edm(s)
        x = x_in.astype(np.float64) / float(c.c_in)
        s2, d2 = s * s, self.sd ** 2
        if self.cons:
            target = self.mu + (x - self.mu) * self.sd / math.sqrt(s2 + d2)
        else:
            target = (d2 * x + s2 * self.mu) / (s2 + d2)
        return ((target - float(c.c_skip) * x) / float(c.c_out)).astype(np.float32)


def test_samplers_solve_the_flow_ode():
    sig = srd.SigmaConfig()
    z = srd.noise_normal(11, np.stack([np.arange(50) % 7, np.arange(50) // 7, np.full(50, 3)], 1), 5)
    k = 0.5 / math.sqrt(80.0 ** 2 + 0.25)
    exact = 0.3 + (80.0 * z.astype(np.float64) - 0.3) * k
    net = _Ideal(sig, False)
    x40, ev = srd.edm_heun_sample(net, sig, 40, z)
    assert ev == 79 == net.calls
    worst = np.abs(x40 - exact).max()
    assert worst < 0.02, worst
    x4, ev4 = srd.edm_heun_sample(_Ideal(sig, False), sig, 4, z)
    assert ev4 == 7 and np.abs(x4 - exact).max() > worst
    x3, ev3 = srd.edm_heun_sample(_Ideal(sig, False), sig, 3, z)
    assert ev3 == 5
    net = _Ideal(sig, True)
    x1 = srd.consistency_sample(net, sig, [np.float32(80.0)], [z])
    assert net.calls == 1 and np.abs(x1 - exact).max() < 1e-4
    z2 = srd.noise_normal(srd.derived_seed(11, 1), np.zeros((50, 3), dtype=np.int64) + np.arange(50)[:, None], 5)
    x2 = srd.consistency_sample(_Ideal(sig, True), sig, [np.float32(80.0), np.float32(0.8)], [z, z2])
    assert np.all(np.isfinite(x2))


def _tiny_model(seed=7, mode="skip"):
    cfg = srd.model_config("tiny", decoder_cpe=mode)
    return cfg, srd.build(cfg, srd.generated_state_dict(cfg, seed))


def _stage2_inputs(n=300, seed=4):
    g = _random_coords(n, (40, 36, 20), seed)
    gen = torch.Generator().manual_seed(seed)
    cond = torch.stack([torch.rand(g.shape[0], generator=gen),
                        torch.randint(1, 5, (g.shape[0],), generator=gen).float() / 4], 1)
    z = torch.randn(g.shape[0], 5, generator=gen)
    return g, cond, z


def test_consistency_at_sigma_min_returns_x():
    cfg, m = _tiny_model()
    g, cond, z = _stage2_inputs()
    net = m.network(g, cond.numpy())
    sig = m.sigma
    x = (np.float32(3.0) * z.numpy()).astype(np.float32)
    out, fv = srd.apply(net, sig.consistency(sig.sigma_min), x)
    assert np.all(np.isfinite(fv)) and np.abs(fv).max() > 1e-3  # the network is not trivially 0
    assert np.array_equal(out, x)
    y = srd.consistency_sample(net, sig, [np.float32(sig.sigma_min)], [z.numpy()])
    assert np.array_equal(y, np.float32(sig.sigma_min) * z.numpy())


def test_stage2_zero_emb_proj_is_the_plain_backbone():
    for mode in ("skip", "sum"):
        cfg, m = _tiny_model(mode=mode)
        g, cond, z = _stage2_inputs()
        sd = {k: v.clone() for k, v in m.state_dict().items()}
        for k in sd:
            if ".emb_proj." in k:
                sd[k].zero_()
        m.load_state_dict(sd)
        bcfg = dict(cfg["stage2"])
        bcfg.pop("decoder_cpe")
        plain = ptv3.build(bcfg, {k[len("stage2.backbone."):]: v for k, v in sd.items()
                                  if k.startswith("stage2.backbone.") and ".emb_proj." not in k}, mode)
        feat = torch.cat([z, cond], 1)
        y_plain, outs_plain = plain(g, feat)
        o = m.stage2(g, z, cond, np.float32(1.0))
        assert torch.equal(o["backbone_out"], y_plain), mode
        for k, v in outs_plain.items():
            assert torch.equal(o["stages"][k], v), (mode, k)
        assert _raises(lambda: plain(g, feat, o["emb"]), ValueError)  # no emb_proj -> no emb
        assert _raises(lambda: m.stage2.backbone(g, feat), ValueError)  # emb_proj -> emb required


def test_stage2_blocks_compose_with_emb():
    """Stage II backbone recomposed from plain blocks: every block sees x + e,
    and in skip mode the first decoder block's cpe convolves skip + e."""
    for mode in ("skip", "sum"):
        cfg, m = _tiny_model(mode=mode)
        g, cond, z = _stage2_inputs()
        c_noise = np.float32(0.7)
        o = m.stage2(g, z, cond, c_noise)
        bb = m.stage2.backbone
        emb = m.stage2.sigma_embed(c_noise)
        mlp = m.stage2.sigma_embed.mlp
        names = [n for n, b in bb.named_modules() if isinstance(b, ptv3.Block)]
        projs = {n: bb.get_submodule(n).emb_proj for n in names}
        with torch.no_grad():
            assert torch.equal(o["emb"], emb)
            assert torch.equal(emb, mlp[2](F.silu(mlp[0](torch.from_numpy(srd.sinusoidal(c_noise, 16))))))
            try:
                for n in names:  # plain blocks: the embedding is added by hand below
                    bb.get_submodule(n).emb_proj = None

                def run(name, x, level, conv_in=None):
                    e = projs[name](F.silu(emb))
                    return bb.get_submodule(name)(x + e, level, None if conv_in is None else conv_in + e)
                l0 = ptv3.make_level(g, bb.orders)
                x = bb.embedding(torch.cat([z, cond], 1), l0)
                a0 = run("enc.enc0.block0", x, l0)
                x1, l1, c1 = bb.enc.enc1.down(a0, l0)
                a1 = run("enc.enc1.block0", x1, l1)
                x2, l2, c2 = bb.enc.enc2.down(a1, l1)
                a2 = run("enc.enc2.block0", x2, l2)
                u1, s1 = bb.dec.dec1.up(a2, a1, c2, return_skip_branch=True)
                d1 = run("dec.dec1.block0", u1, l1, s1 if mode == "skip" else None)
                u0, s0 = bb.dec.dec0.up(d1, a0, c1, return_skip_branch=True)
                d0 = run("dec.dec0.block0", u0, l0, s0 if mode == "skip" else None)
                fo = m.stage2.out_head(d0, l0)
            finally:
                for n in names:
                    bb.get_submodule(n).emb_proj = projs[n]
        assert torch.equal(d0, o["backbone_out"]), mode
        assert torch.equal(fo, o["F"]), mode
    # the two modes really differ, and the embedding matters
    _, ms = _tiny_model(mode="skip")
    _, mu = _tiny_model(mode="sum")
    a = ms.stage2(g, z, cond, c_noise)["F"]
    assert (a - mu.stage2(g, z, cond, c_noise)["F"]).abs().max() > 1e-3
    assert (a - ms.stage2(g, z, cond, np.float32(-1.0))["F"]).abs().max() > 1e-3


def test_stage1_post_processing():
    logits = np.array([[1.0, 1.0, 0.0, 0.0, 0.0],     # tie 0/1 -> 0 (free, dropped)
                       [0.0, 2.0, 2.0, 1.0, 0.0],     # tie 1/2 -> 1
                       [0.0, 0.0, 0.0, 0.0, 3.0],
                       [5.0, 5.0, 5.0, 5.0, 5.0],     # all equal -> 0
                       [0.0, 0.0, 1.0, 1.0, 1.0]], dtype=np.float32)
    ys = np.array([0.1, 0.2, 0.3, 0.4, 0.5], dtype=np.float32)
    labels, keep, cond = srd.stage1_post(ys, logits)
    assert labels.tolist() == [0, 1, 4, 0, 2]
    assert keep.tolist() == [1, 2, 4]
    assert cond.dtype == np.float32 and cond.tolist() == [[np.float32(0.2), 0.25], [np.float32(0.3), 1.0],
                                                          [np.float32(0.5), 0.5]]
    assert srd.near_ties(logits).tolist() == [0, 1, 3, 4]
    # output points: voxel centres of the tiny grid, labels as floats
    x0 = np.array([[0, 1, 0, 0, 0], [1, 0, 0, 0, 0], [0, 0, 0, 0, 9]], dtype=np.float32)
    lab, rows, pts = srd.output_points(x0, np.array([[0, 0, 0], [5, 5, 5], [63, 63, 31]]), srd.TINY_PREPROCESS)
    assert lab.tolist() == [1, 0, 4] and rows.tolist() == [0, 2]
    assert pts.tolist() == [[4.28125, -19.6875, -19.53125, 1.0], [39.71875, 19.6875, 9.53125, 4.0]]


def test_semradiff_permutation_equivariant():
    cfg, m = _tiny_model()
    g = _random_coords(420, (40, 36, 20), 21)
    gen = torch.Generator().manual_seed(21)
    f = torch.rand(g.shape[0], 2, generator=gen)
    f[:, 1] = (f[:, 1] > 0.7).float()
    a = srd.run_pipeline(m, g.numpy(), f.numpy(), seed=5)
    perm = torch.randperm(g.shape[0], generator=torch.Generator().manual_seed(2)).numpy()
    b = srd.run_pipeline(m, g.numpy()[perm], f.numpy()[perm], seed=5)
    s1a, s1b = a["stage1"], b["stage1"]
    for k in ("backbone_out", "struct_mask", "sem_logits"):
        assert np.abs(s1b[k] - s1a[k][perm]).max() < 1e-5, k
    assert np.array_equal(s1b["labels"], s1a["labels"][perm])
    assert 0 < len(s1a["keep"]) < g.shape[0]
    # Stage II rows are in (permuted) input order; match them by voxel
    key = lambda c: [tuple(r) for r in np.asarray(c).tolist()]  # noqa: E731
    ia = {v: i for i, v in enumerate(key(s1a["grid_coord"]))}
    order = np.array([ia[v] for v in key(s1b["grid_coord"])])
    assert np.array_equal(b["z"], a["z"][order])  # noise follows the voxel, not the row
    assert np.abs(b["x0"] - a["x0"][order]).max() < 1e-5
    assert np.array_equal(b["labels"], a["labels"][order])
    assert sorted(key(b["points"])) == sorted(key(a["points"]))


def test_v2_configuration_reads_like_the_runtime():
    v1 = srd.model_config("tiny")
    assert srd.stage2_networks(v1) == {"student": "consistency", "teacher": None}
    assert srd.sigma_embed_entry(v1) == "cpe-input"
    v2 = srd.to_v2(v1, teacher=True)
    assert v2["version"] == 2 and v2["sigma_embed"]["entry"] == "cpe-input"
    assert srd.stage2_networks(v2) == {"student": "consistency", "teacher": "edm"}
    bad = [
        ("version", 3, "version 3"),
        ("stage2_networks", {"teacher": {"preconditioning": "edm"}}, "student` is missing"),
        ("stage2_networks", {"student": {"preconditioning": "ddpm"}}, "'ddpm'"),
        ("stage2_networks", {"student": {"preconditioning": "edm"}, "critic": {}}, "critic"),
    ]
    for key, value, want in bad:
        c = dict(v2, **{key: value})
        try:
            srd.stage2_networks(c)
        except ValueError as e:
            assert want in str(e), (key, e)
        else:
            raise AssertionError(f"{key}={value!r} accepted")
    for entry, want in [("mlp-output", "'mlp-output'"), ("block-input", "cpe-input")]:
        c = dict(v2, sigma_embed={**v2["sigma_embed"], "entry": entry})
        try:
            srd.SemRaDiff(c)
        except ValueError as e:
            assert want in str(e), (entry, e)
        else:
            raise AssertionError(entry)


def test_pack_ships_the_teacher_and_edm_runs_it():
    """pack_model.py: the teacher file's stage2.* become teacher.*; edm:N on
    the packed model is edm:N on the teacher file's Stage II, cd the student's."""
    import pack_model
    cfg = srd.model_config("tiny")
    student = srd.generated_state_dict(cfg, 7)
    teacher = srd.generated_state_dict(cfg, 8)
    teacher.update({k: v for k, v in student.items() if k.startswith("stage1.")})
    packed_cfg, packed = pack_model.pack(cfg, student, cfg, teacher)
    assert srd.stage2_networks(packed_cfg) == {"student": "consistency", "teacher": "edm"}
    for k, v in teacher.items():
        if k.startswith("stage2."):
            assert torch.equal(packed["teacher." + k[len("stage2."):]], v), k
    m = srd.build(packed_cfg, packed)
    t_only = srd.build(cfg, teacher)
    s_only = srd.build(cfg, student)
    g = _random_coords(300, (40, 36, 20), 5)
    f = torch.rand(g.shape[0], 2, generator=torch.Generator().manual_seed(5))
    f[:, 1] = (f[:, 1] > 0.7).float()
    run = lambda mm, s, flag=False: srd.run_pipeline(mm, g.numpy(), f.numpy(), seed=3, sampler=s,  # noqa: E731
                                                     edm_on_student=flag)["x0"]
    edm = run(m, "edm:2")
    assert np.array_equal(edm, run(t_only, "edm:2", True))
    assert not np.array_equal(edm, run(m, "edm:2", True))
    assert np.array_equal(run(m, "cd"), run(s_only, "cd"))
    try:
        run(s_only, "edm:2")
    except ValueError as e:
        assert "no EDM teacher" in str(e) or "has none" in str(e)
    else:
        raise AssertionError("edm:N without a teacher ran")
    other = dict(teacher)
    k = "stage1.sem_head.bias"
    other[k] = other[k] + 1.0
    try:
        pack_model.pack(cfg, student, cfg, other)
    except SystemExit as e:
        assert k in str(e)
    else:
        raise AssertionError("a different Stage I was packed")


def test_semradiff_golden_reproduces():
    """semradiff_tiny_io is what the reference computes now (integers bit
    for bit, floats within GOLDEN_REL_TOL); with $SEMRADIFF_BIN also its
    Stage I input (simulate + preprocess)."""
    from safetensors import safe_open
    from safetensors.torch import load_file
    import make_goldens as mg
    path = REPO / "tests" / "golden" / mg.SRD_FILE
    if not path.exists():
        print("  (no semradiff golden yet, skipped)")
        return
    t = load_file(str(path))
    with safe_open(str(path), "pt") as fh:
        meta = fh.metadata()
    grid, feat = t["input.grid_coord"].numpy(), t["input.feat"].numpy()
    tensors, want_meta = mg.srd_golden(grid, feat)
    assert sorted(tensors) == sorted(t), set(tensors) ^ set(t)
    for k, v in tensors.items():
        _assert_reproduces(v, t[k], k)
    for k, v in want_meta.items():
        if k == "min_top2_gap":  # float-valued: same rule as the float tensors
            got, want = json.loads(meta[k]), json.loads(v)
            assert got.keys() == want.keys(), k
            for name in want:
                assert abs(got[name] - want[name]) <= GOLDEN_REL_TOL * max(1.0, abs(want[name])), (k, name)
        else:
            assert meta[k] == v, k
    cfg = json.loads(meta["config"])
    assert cfg == srd.model_config("tiny") and cfg["preprocess"] == srd.TINY_PREPROCESS
    counts = json.loads(meta["counts"])
    assert counts["M"] == grid.shape[0] and counts["L"] == t["stage1.keep"].shape[0]
    assert counts["N_cd1"] == t["output.cd1.points"].shape[0]
    binary = os.environ.get("SEMRADIFF_BIN")
    if binary:
        g2, f2, _ = mg.srd_simulate_input(binary)
        assert np.array_equal(g2, grid) and np.array_equal(f2, feat), "Stage I input not reproduced"
    else:
        print("  (SEMRADIFF_BIN unset: Stage I input not recomputed)")


# ----------------------------------------------------------------------------
# Trainer helpers (train.py): mirror augmentation and the validation metric
# ----------------------------------------------------------------------------


def test_train_mirror_and_pooled_iou():
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import train

    g = torch.tensor([[0, 0, 0], [3, 63, 1], [5, 10, 31]], dtype=torch.int64)
    m = train.mirror_coords(g, 64)
    assert m.tolist() == [[0, 63, 0], [3, 0, 1], [5, 53, 31]]
    assert torch.equal(train.mirror_coords(m, 64), g), "mirroring twice is the identity"
    assert torch.equal(g[:, 1], torch.tensor([0, 63, 10])), "the input is not modified"
    flags = train.mirror_draws(0, 1000, True)
    assert 400 < flags.sum() < 600 and not train.mirror_draws(0, 1000, False).any()
    # Pooled voxel IoU: classes 1..4, free (0) is not a class; a class in
    # neither labelling is left out of the mean, one only predicted scores 0.
    pred = torch.tensor([1, 1, 2, 0, 3, 0])
    tgt = torch.tensor([1, 2, 2, 1, 0, 0])
    ious, miou = train.pooled_iou(pred, tgt)
    # ground: TP 1, FP 1, FN 1 -> 1/3; tree: TP 1, FN 1 (the voxel predicted ground) -> 1/2;
    # pole: only predicted -> 0; wire: absent -> None.
    assert ious[0] == 1 / 3 and ious[1] == 1 / 2 and ious[2] == 0.0 and ious[3] is None
    assert abs(miou - (1 / 3 + 1 / 2 + 0.0) / 3) < 1e-12


def _main():
    tests = [(n, f) for n, f in sorted(globals().items()) if n.startswith("test_") and callable(f)]
    failed = 0
    for name, fn in tests:
        try:
            fn()
            print(f"PASS {name}")
        except Exception as e:  # noqa: BLE001
            failed += 1
            import traceback
            traceback.print_exc()
            print(f"FAIL {name}: {e!r}")
    print(f"{len(tests) - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(_main())
