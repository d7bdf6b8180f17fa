#!/usr/bin/env python3
"""Self-tests of the PyTorch PTv3 reference.

    python3 -m pytest tools/reference/test_reference.py -q
    python3 tools/reference/test_reference.py          # same, without pytest

The shared folder is located relative to the repository root (../shared
beside the repo, as in CI); SEMRADIFF_SHARED overrides it.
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
from semradiff_ref import ptv3  # noqa: E402
from semradiff_ref import serialization as ser  # noqa: E402

torch.set_num_threads(1)


def shared_dir() -> Path:
    env = os.environ.get("SEMRADIFF_SHARED")
    return Path(env) if env else REPO.parent / "shared"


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
    path = shared_dir() / "vectors" / "serialization.json"
    assert path.exists(), f"missing {path} (set SEMRADIFF_SHARED)"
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


def test_goldens_reproduce():
    """The committed goldens are what the reference computes now (bit for bit)."""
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
        assert torch.equal(y, t["out.feat"]), fname
        for k, v in outs.items():
            ref = t["out." + k]
            assert torch.equal(v.to(ref.dtype), ref), (fname, k)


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
