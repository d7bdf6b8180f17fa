"""Pure-PyTorch, eval-mode, batch-size-1 Point Transformer V3 (ptv3.md).

Module and parameter names reproduce Pointcept's state_dict keys exactly
(without `num_batches_tracked`, which inference never reads).
Computation is float32; call torch.set_num_threads(1) for reproducibility
(the package does so on import).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from . import serialization as ser

LN_EPS = 1e-5
BN_EPS = 1e-3

# ----------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------

_ORDERS = ["z", "z-trans", "hilbert", "hilbert-trans"]


def preset(name: str, in_channels: int = 2) -> dict:
    """Pointcept constructor kwargs of the presets in semradiff.md."""
    if name == "ours-m":
        c = dict(enc_depths=[2, 2, 2, 6, 2], enc_channels=[32, 64, 128, 256, 256],
                 enc_num_head=[2, 4, 8, 16, 16], dec_depths=[2, 2, 2, 2],
                 dec_channels=[64, 64, 128, 256], dec_num_head=[4, 4, 8, 16], patch=1024)
    elif name == "ours-l":
        c = dict(enc_depths=[3, 3, 3, 9, 3], enc_channels=[32, 64, 128, 256, 512],
                 enc_num_head=[4, 8, 16, 32, 32], dec_depths=[3, 3, 3, 3],
                 dec_channels=[64, 64, 128, 256], dec_num_head=[8, 8, 16, 32], patch=2048)
    elif name == "tiny":
        c = dict(enc_depths=[1, 1, 1], enc_channels=[16, 32, 64], enc_num_head=[1, 2, 4],
                 dec_depths=[1, 1], dec_channels=[16, 32], dec_num_head=[1, 2], patch=128)
    else:
        raise ValueError(name)
    S = len(c["enc_depths"])
    p = c.pop("patch")
    return dict(
        in_channels=in_channels,
        order=list(_ORDERS),
        stride=[2] * (S - 1),
        enc_depths=c["enc_depths"],
        enc_channels=c["enc_channels"],
        enc_num_head=c["enc_num_head"],
        enc_patch_size=[p] * S,
        dec_depths=c["dec_depths"],
        dec_channels=c["dec_channels"],
        dec_num_head=c["dec_num_head"],
        dec_patch_size=[p] * (S - 1),
        mlp_ratio=4,
        qkv_bias=True,
        qk_scale=None,
        pre_norm=True,
    )


def _check_config(cfg: dict):
    S = len(cfg["enc_depths"])
    for k in ("enc_channels", "enc_num_head", "enc_patch_size"):
        assert len(cfg[k]) == S, k
    for k in ("dec_depths", "dec_channels", "dec_num_head", "dec_patch_size"):
        assert len(cfg[k]) == S - 1, k
    assert len(cfg["stride"]) == S - 1
    for t in cfg["stride"]:
        assert t >= 1 and (t & (t - 1)) == 0, "stride must be a power of two"
    for o in cfg["order"]:
        assert o in _ORDERS, o
    if not cfg.get("pre_norm", True):
        raise NotImplementedError("only pre_norm=True is part of the contract")


# ----------------------------------------------------------------------------
# Point state
# ----------------------------------------------------------------------------


@dataclass
class Level:
    """Voxel set of one resolution level, plus its serialization."""
    grid_coord: torch.Tensor  # [N,3] int64
    depth: int
    codes: torch.Tensor       # [K,N] int64
    order: torch.Tensor       # [K,N] argsort of codes
    inverse: torch.Tensor     # [K,N] rank of each point
    nbr_cache: dict           # kernel size -> neighbour map

    @property
    def n(self) -> int:
        return int(self.grid_coord.shape[0])


def make_level(grid_coord: torch.Tensor, orders) -> Level:
    g = grid_coord.to(torch.int64)
    if g.ndim != 2 or g.shape[1] != 3:
        raise ValueError("grid_coord must be N x 3")
    if g.shape[0] == 0:
        raise ValueError("empty point cloud")
    if int(g.min()) < 0:
        raise ValueError("grid_coord must be non-negative")
    if torch.unique(g, dim=0).shape[0] != g.shape[0]:
        raise ValueError("duplicate voxels in grid_coord")
    depth, codes, order, inverse = ser.serialize(g, orders)
    return Level(g, depth, codes, order, inverse, {})


# ----------------------------------------------------------------------------
# Layers
# ----------------------------------------------------------------------------


class BatchNorm1d(nn.Module):
    """Eval-mode BatchNorm1d (eps 1e-3); keys weight, bias, running_mean, running_var."""

    def __init__(self, c: int, eps: float = BN_EPS):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(c))
        self.bias = nn.Parameter(torch.zeros(c))
        self.register_buffer("running_mean", torch.zeros(c))
        self.register_buffer("running_var", torch.ones(c))

    def forward(self, x):
        return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                            training=False, momentum=0.0, eps=self.eps)


def neighbour_map(grid_coord: torch.Tensor, k: int):
    """For each kernel offset (i,j,l) in row-major order: (out_idx, in_idx) pairs
    such that grid_coord[in_idx] == grid_coord[out_idx] + (i-c, j-c, l-c), c = k // 2."""
    g = grid_coord.to(torch.int64)
    c = k // 2
    PAD = 8
    BASE = 1 << 18  # coords <= 2^16, +-c, +PAD all fit in 18 bits
    assert int(g.max()) + PAD + c < BASE

    def key(x):
        x = x + PAD
        return (x[:, 0] * BASE + x[:, 1]) * BASE + x[:, 2]

    keys = key(g)
    skeys, perm = torch.sort(keys)
    maps = []
    for i in range(k):
        for j in range(k):
            for l in range(k):
                delta = torch.tensor([i - c, j - c, l - c], dtype=torch.int64)
                q = key(g + delta)
                pos = torch.searchsorted(skeys, q).clamp_(max=skeys.numel() - 1)
                found = skeys[pos] == q
                out_idx = torch.nonzero(found, as_tuple=False).flatten()
                in_idx = perm[pos[out_idx]]
                maps.append((out_idx, in_idx))
    return maps


class SubMConv3d(nn.Module):
    """spconv-2 submanifold conv: weight [out, k, k, k, in]; W[:, i, j, l, :]
    multiplies the input at p + (i-c, j-c, l-c) (plus sign, no flip)."""

    def __init__(self, cin: int, cout: int, k: int, bias: bool):
        super().__init__()
        self.k = k
        self.weight = nn.Parameter(torch.zeros(cout, k, k, k, cin))
        if bias:
            self.bias = nn.Parameter(torch.zeros(cout))
        else:
            self.register_parameter("bias", None)

    def forward(self, x: torch.Tensor, level: Level) -> torch.Tensor:
        k = self.k
        if k not in level.nbr_cache:
            level.nbr_cache[k] = neighbour_map(level.grid_coord, k)
        maps = level.nbr_cache[k]
        cout = self.weight.shape[0]
        out = torch.zeros(x.shape[0], cout, dtype=x.dtype)
        w = self.weight.reshape(cout, k * k * k, -1)
        for o, (out_idx, in_idx) in enumerate(maps):
            if out_idx.numel() == 0:
                continue
            out.index_add_(0, out_idx, x[in_idx] @ w[:, o, :].t())
        if self.bias is not None:
            out = out + self.bias
        return out


class MLP(nn.Module):
    def __init__(self, c: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(c, hidden)
        self.fc2 = nn.Linear(hidden, c)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


def patch_index(n: int, p: int):
    """Patches of sorted positions per ptv3.md.

    Returns (idx [B, K] int64, take) where take(out [B,K,C]) -> [n, C] output per
    sorted position: full patches give all their rows; the overlapping last
    patch (positions n-P..n-1) gives only its last r = n mod P rows.
    """
    if n <= p:
        idx = torch.arange(n).unsqueeze(0)

        def take(o):
            return o[0]
        return idx, take
    nfull, r = divmod(n, p)
    idx = torch.arange(nfull * p).reshape(nfull, p)
    if r:
        idx = torch.cat([idx, torch.arange(n - p, n).unsqueeze(0)], 0)

    def take(o):
        c = o.shape[-1]
        parts = [o[:nfull].reshape(nfull * p, c)]
        if r:
            parts.append(o[nfull, p - r:])
        return torch.cat(parts, 0)
    return idx, take


class SerializedAttention(nn.Module):
    def __init__(self, c: int, heads: int, patch: int, order_index: int, qkv_bias=True, qk_scale=None):
        super().__init__()
        assert c % heads == 0
        self.c, self.h, self.patch, self.order_index = c, heads, patch, order_index
        self.scale = qk_scale or (c // heads) ** -0.5
        self.qkv = nn.Linear(c, 3 * c, bias=qkv_bias)
        self.proj = nn.Linear(c, c)

    def forward(self, x: torch.Tensor, level: Level) -> torch.Tensor:
        n, c = x.shape
        h, d = self.h, c // self.h
        order = level.order[self.order_index % level.order.shape[0]]
        inverse = level.inverse[self.order_index % level.order.shape[0]]
        qkv = self.qkv(x)[order]                        # sorted sequence [n, 3C]
        idx, take = patch_index(n, self.patch)
        g = qkv[idx]                                   # [B, K, 3C]
        B, K, _ = g.shape
        q, k, v = g.reshape(B, K, 3, h, d).permute(2, 0, 3, 1, 4).unbind(0)  # [B,H,K,D]
        attn = (q * self.scale) @ k.transpose(-2, -1)
        attn = torch.softmax(attn, dim=-1)
        o = (attn @ v).transpose(1, 2).reshape(B, K, c)  # channel h*D + j
        o = take(o)[inverse]                           # back to level row order
        return self.proj(o)


class Block(nn.Module):
    def __init__(self, c, heads, patch, order_index, mlp_ratio=4, qkv_bias=True, qk_scale=None,
                 emb_dim: int | None = None):
        super().__init__()
        self.cpe = nn.ModuleList([SubMConv3d(c, c, 3, bias=True), nn.Linear(c, c),
                                  nn.LayerNorm(c, eps=LN_EPS)])
        self.norm1 = nn.ModuleList([nn.LayerNorm(c, eps=LN_EPS)])
        self.attn = SerializedAttention(c, heads, patch, order_index, qkv_bias, qk_scale)
        self.norm2 = nn.ModuleList([nn.LayerNorm(c, eps=LN_EPS)])
        self.mlp = nn.ModuleList([MLP(c, int(c * mlp_ratio))])
        if emb_dim is not None:
            # Sem-RaDiff Stage II (docs/model-format.md): Linear(T -> C) of SiLU(emb).
            self.emb_proj = nn.Linear(emb_dim, c)
        else:
            self.emb_proj = None

    def forward(self, x, level: Level, conv_in: torch.Tensor | None = None,
                emb: torch.Tensor | None = None):
        """conv_in: what the cpe convolution reads, if not x (see
        PointTransformerV3.cpe_after_unpool).

        emb (Stage II only, [T]): e = emb_proj(SiLU(emb)) ([C], the same for
        every row) is added to the block input x -- and to conv_in when the
        cpe reads the skip branch -- before the cpe step."""
        if emb is not None:
            if self.emb_proj is None:
                raise ValueError("this block has no emb_proj (built without emb_dim)")
            e = self.emb_proj(F.silu(emb))
            x = x + e
            if conv_in is not None:
                conv_in = conv_in + e
        elif self.emb_proj is not None:
            raise ValueError("this block needs the sigma embedding (emb)")
        c = self.cpe[0](x if conv_in is None else conv_in, level)
        x = x + self.cpe[2](self.cpe[1](c))
        x = x + self.attn(self.norm1[0](x), level)
        x = x + self.mlp[0](self.norm2[0](x))
        return x


class SerializedPooling(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.stride = stride
        self.proj = nn.Linear(cin, cout)
        self.norm = nn.ModuleList([BatchNorm1d(cout)])

    def forward(self, x, level: Level):
        """Returns (new_x, new_level, cluster [N] int64)."""
        p = (self.stride - 1).bit_length()  # stride = 2^p
        if p > level.depth:
            p = 0
        codes = level.codes >> (3 * p)
        uniq, cluster = torch.unique(codes[0], sorted=True, return_inverse=True)
        m = uniq.numel()
        h = self.proj(x)
        feat = torch.zeros(m, h.shape[1], dtype=h.dtype).scatter_reduce(
            0, cluster.unsqueeze(1).expand_as(h), h, reduce="amax", include_self=False)
        feat = F.gelu(self.norm[0](feat))
        new_grid = torch.zeros(m, 3, dtype=torch.int64)
        new_grid[cluster] = level.grid_coord >> p
        new_codes = torch.zeros(codes.shape[0], m, dtype=torch.int64)
        new_codes[:, cluster] = codes
        # every member of a cluster shares its shifted codes (hierarchical curves)
        assert torch.equal(new_codes[:, cluster], codes)
        assert torch.equal(new_grid[cluster], level.grid_coord >> p)
        order, inverse = ser.orders_from_codes(new_codes)
        new_level = Level(new_grid, level.depth - p, new_codes, order, inverse, {})
        return feat, new_level, cluster


class SerializedUnpooling(nn.Module):
    def __init__(self, cin, cskip, cout):
        super().__init__()
        self.proj = nn.ModuleList([nn.Linear(cin, cout), BatchNorm1d(cout)])
        self.proj_skip = nn.ModuleList([nn.Linear(cskip, cout), BatchNorm1d(cout)])

    def forward(self, x, skip, cluster, return_skip_branch: bool = False):
        a = F.gelu(self.proj_skip[1](self.proj_skip[0](skip)))
        b = F.gelu(self.proj[1](self.proj[0](x)))
        out = a + b[cluster]
        return (out, a) if return_skip_branch else out


class Stem(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = SubMConv3d(cin, cout, 5, bias=False)
        self.norm = BatchNorm1d(cout)


class Embedding(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.stem = Stem(cin, cout)

    def forward(self, x, level):
        return F.gelu(self.stem.norm(self.stem.conv(x, level)))


class Stage(nn.Module):
    pass


CPE_AFTER_UNPOOL = ("sum", "skip")


class PointTransformerV3(nn.Module):
    """cpe_after_unpool selects what the cpe convolution of the FIRST block
    after each unpooling reads:

    - "sum" (default, ptv3.md as written): the block input x, i.e. the
      unpooled sum GELU(BN(Linear_skip(skip))) + GELU(BN(Linear(x)))[cluster].
    - "skip" (what Pointcept's code actually computes): only the skip branch
      GELU(BN(Linear_skip(skip))). Pointcept's SerializedUnpooling sets
      parent.feat to the sum but leaves parent.sparse_conv_feat holding the
      proj_skip output, and the spconv layer of the next Block reads
      sparse_conv_feat. The residual (shortcut) still adds the sum. All other
      blocks re-sync at their end, so only that one convolution is affected.
    """

    def __init__(self, cfg: dict, cpe_after_unpool: str = "sum", emb_dim: int | None = None):
        """emb_dim: width T of the Sem-RaDiff sigma embedding; when given, every
        block (encoder and decoder) gets an `emb_proj` Linear(T -> C) and
        forward() needs `emb` (Stage II). None (default): the plain backbone."""
        super().__init__()
        self.emb_dim = emb_dim
        _check_config(cfg)
        if cpe_after_unpool not in CPE_AFTER_UNPOOL:
            raise ValueError(cpe_after_unpool)
        self.cpe_after_unpool = cpe_after_unpool
        self.cfg = dict(cfg)
        S = len(cfg["enc_depths"])
        self.num_stages = S
        self.orders = list(cfg["order"])
        ec, dc = cfg["enc_channels"], cfg["dec_channels"]
        mr, qb, qs = cfg["mlp_ratio"], cfg["qkv_bias"], cfg["qk_scale"]
        K = len(self.orders)
        self.embedding = Embedding(cfg["in_channels"], ec[0])
        self.enc = nn.Module()
        for s in range(S):
            st = Stage()
            if s > 0:
                st.add_module("down", SerializedPooling(ec[s - 1], ec[s], cfg["stride"][s - 1]))
            for i in range(cfg["enc_depths"][s]):
                st.add_module(f"block{i}", Block(ec[s], cfg["enc_num_head"][s], cfg["enc_patch_size"][s],
                                                 i % K, mr, qb, qs, emb_dim))
            self.enc.add_module(f"enc{s}", st)
        self.dec = nn.Module()
        dcx = list(dc) + [ec[-1]]
        for s in reversed(range(S - 1)):
            st = Stage()
            st.add_module("up", SerializedUnpooling(dcx[s + 1], ec[s], dc[s]))
            for i in range(cfg["dec_depths"][s]):
                st.add_module(f"block{i}", Block(dc[s], cfg["dec_num_head"][s], cfg["dec_patch_size"][s],
                                                 i % K, mr, qb, qs, emb_dim))
            self.dec.add_module(f"dec{s}", st)

    @torch.no_grad()
    def forward(self, grid_coord: torch.Tensor, feat: torch.Tensor, emb: torch.Tensor | None = None):
        """Returns (final feat [N, dec_channels[0]] in input order, stages dict).

        Stage rows: level 0 in input order; a pooled level in cluster order
        (ascending shifted order-0 code). emb: the [T] sigma embedding
        (after sigma_embed.mlp.2), required iff built with emb_dim."""
        cfg = self.cfg
        S = self.num_stages
        x = feat.to(torch.float32)
        if x.ndim != 2 or x.shape[0] != grid_coord.shape[0] or x.shape[1] != cfg["in_channels"]:
            raise ValueError(f"feat must be N x {cfg['in_channels']} with N = len(grid_coord)")
        level = make_level(grid_coord, self.orders)
        outs = {}
        x = self.embedding(x, level)
        outs["embedding.feat"] = x
        skips = []  # (x, level, cluster that maps this level to the next)
        for s in range(S):
            st = getattr(self.enc, f"enc{s}")
            if s > 0:
                nx, nlevel, cluster = st.down(x, level)
                skips.append((x, level, cluster))
                x, level = nx, nlevel
            for i in range(cfg["enc_depths"][s]):
                x = getattr(st, f"block{i}")(x, level, None, emb)
            outs[f"enc{s}.feat"] = x
            outs[f"enc{s}.grid_coord"] = level.grid_coord
        for s in reversed(range(S - 1)):
            st = getattr(self.dec, f"dec{s}")
            skip_x, skip_level, cluster = skips.pop()
            x, skip_branch = st.up(x, skip_x, cluster, return_skip_branch=True)
            level = skip_level
            for i in range(cfg["dec_depths"][s]):
                conv_in = skip_branch if (i == 0 and self.cpe_after_unpool == "skip") else None
                x = getattr(st, f"block{i}")(x, level, conv_in, emb)
            outs[f"dec{s}.feat"] = x
            outs[f"dec{s}.grid_coord"] = level.grid_coord
        return x, outs


def build(cfg: dict, state_dict: dict | None = None, cpe_after_unpool: str = "sum",
          emb_dim: int | None = None) -> PointTransformerV3:
    m = PointTransformerV3(cfg, cpe_after_unpool, emb_dim).eval()
    if state_dict is not None:
        sd = {k: v for k, v in state_dict.items() if not k.endswith(".num_batches_tracked")}
        m.load_state_dict(sd, strict=True)
    return m


def state_shapes(cfg: dict, emb_dim: int | None = None) -> dict:
    """Ordered {key: shape} of the model's state_dict (module registration order)."""
    m = PointTransformerV3(cfg, emb_dim=emb_dim)
    return {k: tuple(v.shape) for k, v in m.state_dict().items()}
