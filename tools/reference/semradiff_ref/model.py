"""Pure-PyTorch reference of the whole Sem-RaDiff model (docs/model-format.md).

Eval mode, batch size 1, float32, single-threaded, built on `ptv3.py`:

- `Stage1`: PTv3 (in_channels 2) + `struct_head` / `sem_head` (SubMConv3d
  k3 with bias on the M input voxels); `stage1_post` = argmax (ties -> lower
  index), keep label != 0, condition C = [y_st, label / (S - 1)].
- `Stage2`: PTv3 (in_channels S + 2) whose every block has an `emb_proj`
  Linear(T -> C), `sigma_embed` (sinusoidal E + mlp.0 / SiLU / mlp.2) and
  `out_head` (SubMConv3d k3 with bias on the L voxels).
- `SemRaDiff`: {stage1, stage2}; its state_dict keys are the table of
  docs/model-format.md (`stage1.backbone.<ptv3 key>`, ...).
- The EDM / consistency preconditioning, the EDM schedule, the samplers and
  the reproducible noise exactly as runtime/src/semradiff/{precond,sampler,
  sigma_embed,noise}.rs, in numpy float32 (one rounding per operation, in
  the Rust operation order).

Scalar float32 formulas are evaluated with numpy float32 scalars; ln, cos
and sin of f32 arguments are bit-exact ports of the Rust libm routines
(libm32.py), so the noise, the preconditioning, the schedule and the
sinusoidal embedding reproduce the runtime's bits (checked against the
Rust code when this was written; see ../README.md).
"""
from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import generated_weights as gw
from . import libm32
from . import ptv3

f32 = np.float32

CLASSES = 5
SIGMA = {"sigma_data": 0.5, "sigma_min": 0.002, "sigma_max": 80.0, "rho": 7.0}
# docs/model-format.md "Presets": (sigma_embed.dim E, sigma_embed.hidden T)
EMBED = {"tiny": (16, 32), "ours-m": (64, 128), "ours-l": (64, 128)}
PRESETS = tuple(EMBED)

# The `tiny` sensor's pre-processing section (tools/src/io/sensor_json.rs,
# = `preprocess.json`'s "config" of `semradiff preprocess --sensor tiny`).
TINY_PREPROCESS = {
    "sensor": {
        "range": {"bins": 48, "min_m": 4.0, "max_m": 40.0},
        "elevation": {"bins": 32, "min_deg": -45.0, "max_deg": 45.0, "spacing": "uniform_angle"},
        "azimuth": {"bins": 64, "min_deg": -25.0, "max_deg": 25.0, "spacing": "uniform_angle"},
    },
    "grid": {"dims": [64, 64, 32], "min": [4.0, -20.0, -20.0], "max": [40.0, 20.0, 10.0]},
    "frames": 5,
    "q_percent": 2.0,
    "cfar": {"guard": 1, "train": 4, "pfa": 0.001, "cross_range": None, "max_detections": 1024},
}


# ----------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------


def backbone_config(preset: str, in_channels: int, decoder_cpe: str = "skip") -> dict:
    """PTV3.json kwargs of one stage (ptv3.preset + our `decoder_cpe`)."""
    cfg = ptv3.preset(preset, in_channels=in_channels)
    cfg["decoder_cpe"] = decoder_cpe
    return cfg


def model_config(preset: str, preprocess: dict | None = None, sampler: str = "cd",
                 decoder_cpe: str = "skip", classes: int = CLASSES) -> dict:
    """The `semradiff.model` configuration JSON (as a dict) of a preset."""
    E, T = EMBED[preset]
    return {
        "format": "semradiff-model",
        "version": 1,
        "preset": preset,
        "classes": classes,
        "stage1": backbone_config(preset, 2, decoder_cpe),
        "stage2": backbone_config(preset, classes + 2, decoder_cpe),
        "sigma_embed": {"dim": E, "hidden": T},
        "sigma": dict(SIGMA),
        "sampler": sampler,
        "preprocess": preprocess if preprocess is not None else TINY_PREPROCESS,
    }


def config_json(cfg: dict) -> str:
    return json.dumps(cfg, sort_keys=True)


# docs/model-format.md "Configuration JSON": version 2 records each Stage II
# network's preconditioning and where the sigma embedding enters a block
# whose cpe reads the skip branch; version 1 means a consistency student,
# no teacher, "cpe-input".
PRECONDITIONINGS = ("consistency", "edm")
SIGMA_EMBED_ENTRIES = ("cpe-input", "block-input")


def stage2_networks(cfg: dict) -> dict:
    """{"student": preconditioning, "teacher": preconditioning or None} of a
    v1 or v2 configuration (ValueError for anything else)."""
    version = cfg.get("version")
    if version == 1:
        if "stage2_networks" in cfg:
            raise ValueError("`stage2_networks` needs version 2")
        return {"student": "consistency", "teacher": None}
    if version != 2:
        raise ValueError(f"configuration version {version!r} is not supported (1 and 2 are)")
    nets = cfg.get("stage2_networks")
    if not isinstance(nets, dict) or "student" not in nets:
        raise ValueError("`stage2_networks.student` is missing")
    out = {"student": None, "teacher": None}
    for key, v in nets.items():
        if key not in out:
            raise ValueError(f"unknown key `stage2_networks.{key}`")
        p = v.get("preconditioning") if isinstance(v, dict) else None
        if p not in PRECONDITIONINGS:
            raise ValueError(f"`stage2_networks.{key}.preconditioning` is {p!r}; known: {PRECONDITIONINGS}")
        out[key] = p
    return out


def sigma_embed_entry(cfg: dict) -> str:
    """`sigma_embed.entry` ("cpe-input" for version 1). The reference, like
    the runtime, computes "cpe-input" only: "block-input" is refused where
    it differs (a decoder_cpe "skip" Stage II)."""
    if cfg.get("version") == 1:
        return "cpe-input"
    entry = cfg.get("sigma_embed", {}).get("entry")
    if entry not in SIGMA_EMBED_ENTRIES:
        raise ValueError(f"`sigma_embed.entry` is {entry!r}; known: {SIGMA_EMBED_ENTRIES}")
    if entry == "block-input" and cfg["stage2"].get("decoder_cpe", "skip") == "skip":
        raise ValueError('`sigma_embed.entry` "block-input" is not supported with decoder_cpe "skip": '
                         'the reference and the runtime add the embedding to the cpe input ("cpe-input")')
    return entry


def to_v2(cfg: dict, teacher: bool, student: str = "consistency") -> dict:
    """A version-2 copy of a v1 or v2 configuration: a `student` network and,
    with `teacher`, an EDM teacher; the entry the reference computes."""
    out = copy.deepcopy(cfg)
    sigma_embed_entry(cfg)
    out["version"] = 2
    out["sigma_embed"] = {**out["sigma_embed"], "entry": out["sigma_embed"].get("entry", "cpe-input")}
    out["stage2_networks"] = {"student": {"preconditioning": student}}
    if teacher:
        out["stage2_networks"]["teacher"] = {"preconditioning": "edm"}
    return out


def _split_backbone(cfg: dict):
    """(Pointcept kwargs without decoder_cpe, cpe_after_unpool mode)."""
    cfg = dict(cfg)
    mode = cfg.pop("decoder_cpe", "skip")
    if mode not in ptv3.CPE_AFTER_UNPOOL:
        raise ValueError(f"decoder_cpe must be 'skip' or 'sum', got {mode!r}")
    return cfg, mode


# ----------------------------------------------------------------------------
# Preconditioning, schedule, sigma embedding (f32, the Rust formulas)
# ----------------------------------------------------------------------------


ln32 = libm32.logf    # runtime math::ln  = libm::logf
cos32 = libm32.cosf   # runtime math::cos = libm::cosf (default features, not fast-math)
sin32 = libm32.sinf   # runtime math::sin = libm::sinf


def sqrt32(x):
    """f32 sqrt (correctly rounded, like libm sqrtf)."""
    return np.sqrt(np.asarray(x, dtype=np.float32))


@dataclass(frozen=True)
class Scalings:
    c_skip: np.float32
    c_out: np.float32
    c_in: np.float32
    c_noise: np.float32


@dataclass(frozen=True)
class SigmaConfig:
    sigma_data: float = 0.5
    sigma_min: float = 0.002
    sigma_max: float = 80.0
    rho: float = 7.0

    @classmethod
    def from_json(cls, d: dict) -> "SigmaConfig":
        return cls(**{k: float(d[k]) for k in ("sigma_data", "sigma_min", "sigma_max", "rho")})

    def edm(self, sigma) -> Scalings:
        """precond.rs `edm`: c_skip = sd^2/(s^2+sd^2), c_out = s sd/sqrt(s^2+sd^2),
        c_in = 1/sqrt(s^2+sd^2), c_noise = ln(s)/4 (all f32)."""
        s, sd = f32(sigma), f32(self.sigma_data)
        d2 = s * s + sd * sd
        root = f32(sqrt32(d2))
        return Scalings(sd * sd / d2, s * sd / root, f32(1.0) / root, f32(ln32(s)) / f32(4.0))

    def consistency(self, sigma) -> Scalings:
        """precond.rs `consistency`: c_skip = sd^2/((s-smin)^2+sd^2),
        c_out = sd (s-smin)/sqrt(s^2+sd^2), c_in as EDM."""
        s, sd = f32(sigma), f32(self.sigma_data)
        shifted = s - f32(self.sigma_min)
        root = f32(sqrt32(s * s + sd * sd))
        return Scalings(sd * sd / (shifted * shifted + sd * sd), sd * shifted / root,
                        f32(1.0) / root, f32(ln32(s)) / f32(4.0))

    def edm_schedule(self, n: int) -> np.ndarray:
        """precond.rs `edm_schedule`: n + 1 values, s_i (f64 math, rounded to
        f32) for i < n and s_n = 0."""
        if n < 1:
            raise ValueError("n >= 1")
        inv_rho = 1.0 / float(f32(self.rho))
        a = float(f32(self.sigma_max)) ** inv_rho
        b = float(f32(self.sigma_min)) ** inv_rho
        out = np.zeros(n + 1, dtype=np.float32)
        for i in range(n):
            t = i / (n - 1) if n > 1 else 0.0
            out[i] = f32((a + t * (b - a)) ** float(f32(self.rho)))
        return out


def sinusoidal(c_noise, dim: int) -> np.ndarray:
    """sigma_embed.rs: freq_i = f32((1/10000)^(i/(E/2-1))) (f64 pow), arg =
    c_noise * freq_i (f32), e = [cos(arg), sin(arg)] (E values, f32)."""
    if dim < 4 or dim % 2:
        raise ValueError("sigma_embed.dim must be even and at least 4")
    half = dim // 2
    freq = np.array([(1.0 / 10000.0) ** (i / (half - 1)) for i in range(half)], dtype=np.float64).astype(np.float32)
    arg = f32(c_noise) * freq
    return np.concatenate([cos32(arg), sin32(arg)]).astype(np.float32)


# ----------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------


def _level(grid_coord: torch.Tensor, orders) -> ptv3.Level:
    return ptv3.make_level(grid_coord, orders)


class Stage1(nn.Module):
    def __init__(self, cfg: dict, classes: int = CLASSES):
        super().__init__()
        bcfg, mode = _split_backbone(cfg)
        if bcfg["in_channels"] != 2:
            raise ValueError("Stage I has in_channels 2")
        self.classes = classes
        self.backbone = ptv3.PointTransformerV3(bcfg, mode)
        c0 = bcfg["dec_channels"][0]
        self.struct_head = ptv3.SubMConv3d(c0, 1, 3, bias=True)
        self.sem_head = ptv3.SubMConv3d(c0, classes, 3, bias=True)

    @torch.no_grad()
    def forward(self, grid_coord: torch.Tensor, feat: torch.Tensor) -> dict:
        """grid_coord [M,3] int, feat [M,2] = [I_c, I_p]. Returns backbone_out
        [M,C0], struct_mask [M] (after sigmoid), sem_logits [M,S], stages."""
        h, stages = self.backbone(grid_coord, feat)
        level = _level(grid_coord, self.backbone.orders)
        y_st = torch.sigmoid(self.struct_head(h, level))[:, 0].contiguous()
        logits = self.sem_head(h, level)
        return {"backbone_out": h, "struct_mask": y_st, "sem_logits": logits, "stages": stages}


def argmax_lower(x: np.ndarray) -> np.ndarray:
    """Row argmax, ties -> the lower index (explicit strict-greater scan)."""
    x = np.asarray(x)
    best = np.zeros(x.shape[0], dtype=np.int64)
    for c in range(1, x.shape[1]):
        best = np.where(x[:, c] > x[np.arange(x.shape[0]), best], c, best)
    return best


def stage1_post(struct_mask: np.ndarray, logits: np.ndarray, classes: int = CLASSES):
    """Returns (labels [M], keep [L] indices into M (input order), condition [L,2])."""
    labels = argmax_lower(logits)
    keep = np.nonzero(labels != 0)[0]
    cond = np.stack([np.asarray(struct_mask, dtype=np.float32)[keep],
                     labels[keep].astype(np.float32) / f32(classes - 1)], 1).astype(np.float32)
    return labels, keep, cond


class SigmaEmbed(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    @torch.no_grad()
    def forward(self, c_noise) -> torch.Tensor:
        """[T] = mlp.2(SiLU(mlp.0(sinusoidal_E(c_noise))))."""
        e = torch.from_numpy(sinusoidal(c_noise, self.dim))
        return self.mlp(e)


class Stage2(nn.Module):
    def __init__(self, cfg: dict, embed_dim: int, embed_hidden: int, classes: int = CLASSES):
        super().__init__()
        bcfg, mode = _split_backbone(cfg)
        if bcfg["in_channels"] != classes + 2:
            raise ValueError("Stage II has in_channels S + 2")
        self.classes = classes
        self.backbone = ptv3.PointTransformerV3(bcfg, mode, emb_dim=embed_hidden)
        self.sigma_embed = SigmaEmbed(embed_dim, embed_hidden)
        c0 = bcfg["dec_channels"][0]
        self.out_head = ptv3.SubMConv3d(c0, classes, 3, bias=True)

    @torch.no_grad()
    def forward(self, grid_coord: torch.Tensor, x_in: torch.Tensor, cond: torch.Tensor, c_noise) -> dict:
        """F(x_in; c_noise, C): grid_coord [L,3], x_in [L,S] (already c_in x),
        cond [L,2]. Returns F [L,S], emb [T], backbone_out [L,C0], stages."""
        emb = self.sigma_embed(c_noise)
        feat = torch.cat([x_in.to(torch.float32), cond.to(torch.float32)], 1)
        h, stages = self.backbone(grid_coord, feat, emb)
        level = _level(grid_coord, self.backbone.orders)
        return {"F": self.out_head(h, level), "emb": emb, "backbone_out": h, "stages": stages}


class SemRaDiff(nn.Module):
    """Both stages; state_dict keys = docs/model-format.md."""

    def __init__(self, cfg: dict):
        super().__init__()
        self.cfg = cfg
        S = int(cfg["classes"])
        self.classes = S
        self.sigma = SigmaConfig.from_json(cfg["sigma"])
        self.stage1 = Stage1(cfg["stage1"], S)
        self.networks = stage2_networks(cfg)
        self.sigma_embed_entry = sigma_embed_entry(cfg)
        E, T = int(cfg["sigma_embed"]["dim"]), int(cfg["sigma_embed"]["hidden"])
        self.stage2 = Stage2(cfg["stage2"], E, T, S)
        # The EDM teacher (`teacher.*`): a second Stage II of the same configuration.
        self.teacher = Stage2(cfg["stage2"], E, T, S) if self.networks["teacher"] else None

    def network(self, grid_coord: torch.Tensor, cond: np.ndarray, which: str = "student"):
        """The Denoiser of sampler.rs: (x_in [L,S] np.f32, c_noise) -> F [L,S]
        np.f32, of the student (`stage2`) or the `teacher`."""
        g = torch.as_tensor(grid_coord).to(torch.int64)
        c = torch.from_numpy(np.ascontiguousarray(cond, dtype=np.float32))
        stage = self.stage2 if which == "student" else self.teacher
        if stage is None:
            raise ValueError("this model has no EDM teacher")

        def net(x_in: np.ndarray, c_noise) -> np.ndarray:
            x = torch.from_numpy(np.ascontiguousarray(x_in, dtype=np.float32))
            return stage(g, x, c, c_noise)["F"].numpy().astype(np.float32)
        return net

    def stage2_network_for(self, kind: str, edm_on_student: bool = False):
        """(network, preconditioning) a sampler runs (model.rs
        `stage2_network_for`): cd the student with its own, edm the teacher
        with its own, or with `edm_on_student` the student with EDM's."""
        if kind == "cd":
            return "student", self.networks["student"]
        if edm_on_student:
            return "student", "edm"
        if self.networks["teacher"] is None:
            raise ValueError("edm:N runs the EDM teacher and this model has none; pass edm_on_student")
        return "teacher", self.networks["teacher"]


def build(cfg: dict, state_dict: dict | None = None) -> SemRaDiff:
    m = SemRaDiff(cfg).eval()
    if state_dict is not None:
        sd = {k: v for k, v in state_dict.items() if not k.endswith(".num_batches_tracked")}
        m.load_state_dict(sd, strict=True)
    return m


def state_shapes(cfg: dict) -> dict:
    """Ordered {full key: shape} of the model (module registration order)."""
    m = SemRaDiff(cfg)
    return {k: tuple(v.shape) for k, v in m.state_dict().items()}


def generated_state_dict(cfg: dict, seed: int) -> dict:
    """GENERATED_WEIGHTS.md with name = the full key (`stage1.backbone....`)."""
    return gw.generate_state_dict(state_shapes(cfg), seed)


def param_count(cfg: dict) -> dict:
    """Values per stage (buffers included: BatchNorm running statistics)."""
    sh = state_shapes(cfg)
    out = {"stage1": 0, "stage2": 0, "teacher": 0, "buffers": 0}
    for k, s in sh.items():
        n = int(np.prod(s))
        out[k.split(".", 1)[0]] += n
        if k.endswith(".running_mean") or k.endswith(".running_var"):
            out["buffers"] += n
    out["total"] = out["stage1"] + out["stage2"] + out["teacher"]
    out["parameters"] = out["total"] - out["buffers"]
    return out


# ----------------------------------------------------------------------------
# Noise (runtime/src/semradiff/noise.rs)
# ----------------------------------------------------------------------------

_MASK21 = np.uint64(0x1FFFFF)


def _open_unit(z: np.ndarray) -> np.ndarray:
    """((z >> 40) as f32 + 0.5) * (1 / 2^24), f32 ops (the + 0.5 rounds to
    even for k >= 2^23, as in Rust)."""
    k = (z >> np.uint64(40)).astype(np.float32)
    return (k + f32(0.5)) * f32(1.0 / 16777216.0)


def noise_normal(seed: int, coords: np.ndarray, channels: int) -> np.ndarray:
    """Noise::new(seed).normal(coord, c) for every row of coords [L,3] and
    channel c < channels: [L, channels] f32. u64 wrap-around arithmetic."""
    coords = np.asarray(coords, dtype=np.int64)
    if coords.size and (coords.min() < 0 or coords.max() >= (1 << 21)):
        raise ValueError("noise coordinates must be in [0, 2^21)")
    c = coords.astype(np.uint64)
    seed_key = gw.splitmix64(np.array([seed & gw.M64], dtype=np.uint64))[0]
    packed = (c[:, 0] & _MASK21) | ((c[:, 1] & _MASK21) << np.uint64(21)) | (c[:, 2] << np.uint64(42))
    key = gw.splitmix64(seed_key ^ packed)
    out = np.zeros((coords.shape[0], channels), dtype=np.float32)
    tau = f32(2.0 * math.pi)  # core::f32::consts::TAU
    with np.errstate(over="ignore"):
        for ch in range(channels):
            pair = np.uint64(ch // 2)
            u1 = _open_unit(gw.splitmix64(key + np.uint64(2) * pair))
            u2 = _open_unit(gw.splitmix64(key + np.uint64(2) * pair + np.uint64(1)))
            r = sqrt32(f32(-2.0) * ln32(u1))
            theta = tau * u2
            out[:, ch] = r * (cos32(theta) if ch % 2 == 0 else sin32(theta))
    return out


def derived_seed(seed: int, k: int) -> int:
    """Seed of the k-th (k >= 1) re-noising of multi-step consistency sampling."""
    return int(gw.splitmix64(np.array([(seed + k) & gw.M64], dtype=np.uint64))[0])


# ----------------------------------------------------------------------------
# Samplers (runtime/src/semradiff/sampler.rs), numpy f32
# ----------------------------------------------------------------------------


def apply(net, sc: Scalings, x: np.ndarray):
    """out = c_skip x + c_out F(c_in x). Returns (out, F)."""
    x = np.asarray(x, dtype=np.float32)
    fv = net(sc.c_in * x, sc.c_noise)
    return (sc.c_skip * x + sc.c_out * fv).astype(np.float32), fv


def scalings_of(sigma: SigmaConfig, preconditioning: str):
    """precond.rs `Preconditioning::scalings`."""
    return {"consistency": sigma.consistency, "edm": sigma.edm}[preconditioning]


def consistency_sample(net, sigma: SigmaConfig, sigmas, noises, preconditioning: str = "consistency") -> np.ndarray:
    """Consistency sampling at `sigmas` (first usually sigma_max) with one
    standard-normal array per sigma: x = s0 z0; y = f(x; s0); then
    x = y + sqrt(s^2 - smin^2) z_k, y = f(x; s)."""
    out = None
    for k, s in enumerate(sigmas):
        s = f32(s)
        z = np.asarray(noises[k], dtype=np.float32)
        if k == 0:
            x = s * z
        else:
            scale = f32(sqrt32(s * s - f32(sigma.sigma_min) * f32(sigma.sigma_min)))
            x = scale * z + out
        out, _ = apply(net, scalings_of(sigma, preconditioning)(s), x)
    return out


def edm_heun_sample(net, sigma: SigmaConfig, steps: int, z: np.ndarray, preconditioning: str = "edm"):
    """EDM Heun on the n-step schedule from x = s_0 z; 2n - 1 evaluations (no
    correction on the last step to 0). Returns (x0, evaluations)."""
    sched = sigma.edm_schedule(steps)
    x = sched[0] * np.asarray(z, dtype=np.float32)
    evals = 0
    for i in range(steps):
        s, s_next = sched[i], sched[i + 1]
        h = s_next - s
        o, _ = apply(net, scalings_of(sigma, preconditioning)(s), x)
        evals += 1
        d = (x - o) / s
        y = x + h * d
        if s_next > f32(0.0):
            o2, _ = apply(net, scalings_of(sigma, preconditioning)(s_next), y)
            evals += 1
            d2 = (y - o2) / s_next
            y = x + (h * f32(0.5)) * (d + d2)
        x = y.astype(np.float32)
    return x, evals


def parse_sampler(text: str, sigma: SigmaConfig | None = None):
    """The runtime's sampler strings (sampler.rs `SamplerKind::parse`):
    `cd` -> ("cd", [smax]); `cd:N` -> ("cd", the first N sigmas of the EDM
    schedule with N + 1 steps); `cd:S1,S2,...` -> ("cd", those sigmas);
    `edm:N` -> ("edm", N)."""
    sigma = sigma or SigmaConfig()
    name, _, arg = text.partition(":")
    if name == "cd" and not arg:
        return "cd", [f32(sigma.sigma_max)]
    if name == "cd" and ("," in arg or "." in arg):
        sig = [f32(float(v)) for v in arg.split(",")]
        if any(b >= a for a, b in zip(sig, sig[1:])) or any(not (v > f32(sigma.sigma_min)) for v in sig):
            raise ValueError("consistency sigmas must decrease and stay above sigma_min")
        return "cd", sig
    if name == "cd" and arg.isdigit() and 1 <= int(arg) <= 8:
        n = int(arg)
        return "cd", list(sigma.edm_schedule(n + 1)[:n])
    if name == "edm" and arg.isdigit() and int(arg) >= 1:
        return "edm", int(arg)
    raise ValueError(f"sampler {text!r}: expected cd, cd:N, cd:S1,S2,... or edm:N")


# ----------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------


def voxel_size(preprocess: dict) -> np.ndarray:
    g = preprocess["grid"]
    return ((np.array(g["max"], dtype=np.float32) - np.array(g["min"], dtype=np.float32))
            / np.array(g["dims"], dtype=np.float32)).astype(np.float32)


def voxel_centres(grid_coord: np.ndarray, preprocess: dict) -> np.ndarray:
    """grid_min + (idx + 0.5) * voxel_size, f32 ops (sensor.rs voxel_centre)."""
    vs = voxel_size(preprocess)
    lo = np.array(preprocess["grid"]["min"], dtype=np.float32)
    idx = np.asarray(grid_coord).astype(np.float32)
    return (lo + (idx + f32(0.5)) * vs).astype(np.float32)


def output_points(x0: np.ndarray, grid_coord: np.ndarray, preprocess: dict):
    """(labels [L], kept rows [N], points [N,4] = x, y, z, label)."""
    labels = argmax_lower(x0)
    rows = np.nonzero(labels != 0)[0]
    xyz = voxel_centres(np.asarray(grid_coord)[rows], preprocess)
    pts = np.concatenate([xyz, labels[rows].astype(np.float32)[:, None]], 1).astype(np.float32)
    return labels, rows, pts


def near_ties(x: np.ndarray, tol: float = 1e-4) -> np.ndarray:
    """Rows whose two largest values are within 2 tol max(1, |top|) (either
    could come out first under the golden tolerance)."""
    s = np.sort(np.asarray(x, dtype=np.float64), axis=1)
    top, second = s[:, -1], s[:, -2]
    return np.nonzero(top - second <= 2.0 * tol * np.maximum(1.0, np.abs(top)))[0]


# ----------------------------------------------------------------------------
# Whole pipeline
# ----------------------------------------------------------------------------


def run_stage1(model: SemRaDiff, grid_coord: np.ndarray, feat: np.ndarray) -> dict:
    g = torch.from_numpy(np.asarray(grid_coord).astype(np.int64))
    o = model.stage1(g, torch.from_numpy(np.ascontiguousarray(feat, dtype=np.float32)))
    ys = o["struct_mask"].numpy()
    lg = o["sem_logits"].numpy()
    labels, keep, cond = stage1_post(ys, lg, model.classes)
    return {"backbone_out": o["backbone_out"].numpy(), "struct_mask": ys, "sem_logits": lg,
            "labels": labels, "keep": keep, "condition": cond,
            "grid_coord": np.asarray(grid_coord)[keep]}


def run_pipeline(model: SemRaDiff, grid_coord: np.ndarray, feat: np.ndarray, seed: int,
                 sampler: str | None = None, edm_on_student: bool = False) -> dict:
    """Stage I -> Stage II with the Rust noise for `seed` -> points (`edm:N`
    on the teacher unless `edm_on_student`)."""
    s1 = run_stage1(model, grid_coord, feat)
    g2 = s1["grid_coord"]
    sig = model.sigma
    kind, arg = parse_sampler(sampler or model.cfg.get("sampler", "cd"), sig)
    which, precond = model.stage2_network_for(kind, edm_on_student)
    net = model.network(g2, s1["condition"], which)
    S = model.classes
    z = noise_normal(seed, g2, S)
    if kind == "cd":
        noises = [z] + [noise_normal(derived_seed(seed, k), g2, S) for k in range(1, len(arg))]
        x0 = consistency_sample(net, sig, arg, noises, precond)
    else:
        x0, _ = edm_heun_sample(net, sig, arg, z, precond)
    labels, rows, pts = output_points(x0, g2, model.cfg["preprocess"])
    return {"stage1": s1, "z": z, "x0": x0, "labels": labels, "rows": rows, "points": pts}
