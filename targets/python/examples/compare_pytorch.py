"""Your PTv3 in PyTorch vs semradiff.backbone_run, stage by stage.

    python targets/python/examples/compare_pytorch.py

"Your" model here is the repository's pure-PyTorch PTv3
(tools/reference/semradiff_ref/ptv3.py, which agrees with Pointcept to
1e-5) with the golden tiny weights; swap in your own ``model``,
``state_dict``, ``grid_coord`` and ``feat``. Prints the largest relative
error |ours - torch| / max(1, |torch|) of every stage (rows of pooled levels
matched by grid_coord). Without torch it says so and exits 0.
"""

import json
import struct
import sys
from pathlib import Path

import numpy as np

import semradiff

ROOT = Path(__file__).resolve().parents[3]


def read_safetensors(path):
    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {})
    dt = {"F32": "<f4", "I32": "<i4"}
    return {k: np.frombuffer(data[8 + n + t["data_offsets"][0]:8 + n + t["data_offsets"][1]],
                             dtype=dt[t["dtype"]]).reshape(t["shape"]).copy() for k, t in header.items()}, meta


def rows_by_coord(feat, coords, want_coords):
    index = {tuple(c): i for i, c in enumerate(coords)}
    return feat[[index[tuple(c)] for c in want_coords]]


def main() -> int:
    try:
        import torch
    except ImportError:
        print("compare_pytorch: torch is not installed; skipping (pip install torch to run it)")
        return 0
    sys.path.insert(0, str(ROOT / "tools" / "reference"))
    from semradiff_ref import ptv3  # the PyTorch PTv3 standing in for yours

    io, meta = read_safetensors(ROOT / "tests/golden/ptv3_tiny_io.safetensors")
    weights, _ = read_safetensors(ROOT / "tests/golden/ptv3_tiny_weights.safetensors")
    cfg = json.loads(meta["config"])
    state_dict = {k.removeprefix("backbone."): torch.from_numpy(v.copy()) for k, v in weights.items()}
    # The goldens use Pointcept's decoder semantics (tests/golden/README.md).
    model = ptv3.build(cfg, state_dict, cpe_after_unpool=meta["cpe_after_unpool"])
    grid_coord, feat = io["grid_coord"], io["feat"]

    # The three lines: the same weights and points through both.
    theirs_out, theirs = model(torch.from_numpy(grid_coord.astype(np.int64)), torch.from_numpy(feat))
    ours = semradiff.backbone_run(cfg, {k: v.numpy() for k, v in model.state_dict().items()}, grid_coord, feat)
    theirs = {"feat": theirs_out, **theirs}

    print(f"{'stage':<16} {'rows':>6} {'max rel. error':>16}")
    worst = 0.0
    for key in sorted(k for k in theirs if k.endswith("feat")):
        t = theirs[key].detach().numpy()
        o = ours[key]
        stage = key.removesuffix(".feat")
        if stage != "feat" and f"{stage}.grid_coord" in ours:
            o = rows_by_coord(o, ours[f"{stage}.grid_coord"], theirs[f"{stage}.grid_coord"].numpy())
        err = float(np.max(np.abs(o - t) / np.maximum(1.0, np.abs(t))))
        worst = max(worst, err)
        print(f"{stage:<16} {len(t):>6} {err:>16.3e}")
    print(f"worst: {worst:.3e} ({'ok' if worst <= 1e-4 else 'ABOVE'} the 1e-4 golden tolerance)")
    return 0 if worst <= 1e-4 else 1


if __name__ == "__main__":
    sys.exit(main())
