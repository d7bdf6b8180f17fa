#!/usr/bin/env python3
"""Optional: compare the reference with Pointcept's own PTv3 code.

Nothing of Pointcept is shipped here. Point --pointcept at a checkout of the
public repository Pointcept/PointTransformerV3 (the folder that holds
`model.py` and `serialization/`). Needs, besides requirements.txt:
`pip install spconv==2.3.8 addict` (spconv's CPU build). torch_scatter and
timm are replaced by tiny local stand-ins (segment_csr via scatter_reduce,
DropPath as identity; drop_path is 0 in eval anyway). spconv's CPU
submanifold conv has no bias support, so the bias is added after the conv.

    python3 tools/reference/crosscheck_pointcept.py --pointcept /path/to/PointTransformerV3

For every golden input file it runs Pointcept (eval, enable_flash=False,
shuffle_orders=False everywhere incl. the poolings, one thread) with the
golden's generated weights and prints, per stage, the max of
|a - b| / max(1, |b|) against the reference in both cpe_after_unpool modes.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
torch.set_num_threads(1)

_SCATTER = '''import torch
def segment_csr(src, indptr, reduce="sum"):
    counts = indptr[1:] - indptr[:-1]
    seg = torch.repeat_interleave(torch.arange(counts.numel()), counts)
    out = torch.zeros((counts.numel(),) + tuple(src.shape[1:]), dtype=src.dtype)
    red = {"max": "amax", "min": "amin", "mean": "mean", "sum": "sum"}[reduce]
    idx = seg.view(-1, *([1] * (src.dim() - 1))).expand_as(src)
    return out.scatter_reduce(0, idx, src, reduce=red, include_self=False)
'''
_DROPPATH = '''import torch.nn as nn
class DropPath(nn.Module):
    def __init__(self, p=0.0):
        super().__init__()
    def forward(self, x):
        return x
'''


def _setup(pointcept: Path) -> Path:
    tmp = Path(tempfile.mkdtemp(prefix="ptv3_crosscheck_"))
    (tmp / "torch_scatter").mkdir()
    (tmp / "torch_scatter" / "__init__.py").write_text(_SCATTER)
    (tmp / "timm" / "models" / "layers").mkdir(parents=True)
    (tmp / "timm" / "__init__.py").write_text("")
    (tmp / "timm" / "models" / "__init__.py").write_text("")
    (tmp / "timm" / "models" / "layers" / "__init__.py").write_text(_DROPPATH)
    pkg = tmp / "pointcept_ptv3"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "model.py").symlink_to(pointcept / "model.py")
    (pkg / "serialization").symlink_to(pointcept / "serialization")
    sys.path.insert(0, str(tmp))
    return tmp


def _pointcept_outputs(cfg, sd, grid, feat):
    import spconv.pytorch as spc
    from pointcept_ptv3.model import PointTransformerV3, SerializedPooling
    m = PointTransformerV3(**cfg, drop_path=0.0, shuffle_orders=False,
                           enable_flash=False, enable_rpe=False).eval()
    for mod in m.modules():
        if isinstance(mod, SerializedPooling):
            mod.shuffle_orders = False  # Pointcept shuffles here whatever the model says
    missing, unexpected = m.load_state_dict(sd, strict=False)
    assert not unexpected and all(k.endswith("num_batches_tracked") for k in missing), (missing, unexpected)
    for mod in m.modules():
        if isinstance(mod, spc.SubMConv3d) and mod.bias is not None:
            b = mod.bias.detach().clone()
            mod.bias = None
            orig = mod.forward

            def fwd(x, orig=orig, b=b):
                y = orig(x)
                return y.replace_feature(y.features + b)
            mod.forward = fwd
    caps = {}

    def hook(name):
        def f(mod, inp, out):
            caps[name] = (out.feat.detach().clone(), out.grid_coord.detach().clone())
        return f
    m.embedding.register_forward_hook(hook("embedding"))
    for n, mod in m.enc.named_children():
        mod.register_forward_hook(hook(n))
    for n, mod in m.dec.named_children():
        mod.register_forward_hook(hook(n))
    with torch.no_grad():
        out = m(dict(feat=feat, grid_coord=grid, coord=grid.float(),
                     offset=torch.tensor([grid.shape[0]])))
    caps["final"] = (out.feat, out.grid_coord)
    return caps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pointcept", required=True, type=Path)
    ap.add_argument("--golden", type=Path, default=REPO / "tests" / "golden")
    args = ap.parse_args(argv)
    _setup(args.pointcept.resolve())
    from safetensors import safe_open
    from safetensors.torch import load_file
    from semradiff_ref import generated_weights as gw
    from semradiff_ref import ptv3
    for fname in ("ptv3_tiny_io.safetensors", "ptv3_oursm_io.safetensors", "ptv3_orders_io.safetensors"):
        path = args.golden / fname
        t = load_file(str(path))
        with safe_open(str(path), "pt") as fh:
            meta = fh.metadata()
        cfg = json.loads(meta["config"])
        sd = gw.generate_state_dict(ptv3.state_shapes(cfg), int(meta["seed"]))
        grid, feat = t["grid_coord"].long(), t["feat"]
        pc = _pointcept_outputs(cfg, sd, grid, feat)
        print(f"{fname}:")
        for mode in ptv3.CPE_AFTER_UNPOOL:
            y, outs = ptv3.build(cfg, sd, cpe_after_unpool=mode)(grid, feat)
            outs = dict(outs, final=y)
            worst = 0.0
            parts = []
            for name, (pf, pg) in pc.items():
                key = "embedding.feat" if name == "embedding" else ("final" if name == "final" else name + ".feat")
                ref = outs[key]
                if name not in ("embedding", "final"):
                    assert torch.equal(pg.long(), outs[name + ".grid_coord"].long()), name
                err = ((pf - ref).abs() / ref.abs().clamp(min=1)).max().item()
                worst = max(worst, err)
                parts.append(f"{name}={err:.1e}")
            print(f"  cpe_after_unpool={mode:4s} worst {worst:.2e}  " + " ".join(parts))


if __name__ == "__main__":
    main()
