"""Shared fixtures: the repository's files, the `semradiff` command line, a
simulated `tiny` sequence with `semradiff run`'s output on it.

The command line is `$SEMRADIFF_CLI`, else `target/debug/semradiff` (what
`cargo build -p semradiff-tools --bin semradiff --profile test` builds;
ci.sh builds it first)."""

import json
import os
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
GOLDEN = ROOT / "tests" / "golden"
MODELS = ROOT / "models"
# Sequence, seed and frames of the bit-identity comparisons.
SEQ_FRAMES = 4
SEQ_SEED = 3
RUN_SEED = 7


def cli_path() -> Path:
    env = os.environ.get("SEMRADIFF_CLI")
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    p = Path(env) if env else target / "debug" / "semradiff"
    if not p.is_file():
        pytest.fail(f"the semradiff command line is not at {p}: build it with "
                    "`cargo build -p semradiff-tools --bin semradiff --profile test` or set SEMRADIFF_CLI")
    return p


def cli(*args: str) -> subprocess.CompletedProcess:
    r = subprocess.run([str(cli_path()), *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, f"semradiff {' '.join(map(str, args))} failed:\n{r.stderr}"
    return r


def read_safetensors(path: Path):
    """A safetensors file as ({name: ndarray}, metadata); F32 / I32 / F16 only."""
    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {})
    dtypes = {"F32": "<f4", "I32": "<i4", "F16": "<f2"}
    out = {}
    for name, t in header.items():
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(data[8 + n + a:8 + n + b], dtype=dtypes[t["dtype"]]).reshape(t["shape"])
    return out, meta


def read_ply_points(path: Path) -> np.ndarray:
    """`semradiff run`'s binary PLY (x, y, z float, label uchar, rgb) as POINT_DTYPE."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    props = [l.split()[1:] for l in header if l.startswith("property")]
    assert [p[1] for p in props][:4] == ["x", "y", "z", "label"], props
    types = {"float": "<f4", "uchar": "u1"}
    dt = np.dtype([(name, types[ty]) for ty, name in props])
    rows = np.frombuffer(data[end:], dtype=dt)
    out = np.empty(len(rows), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])
    for f in ("x", "y", "z", "label"):
        out[f] = rows[f]
    return out


def read_tum(path: Path):
    """TUM lines `t tx ty tz qx qy qz qw` -> [(t, [tx, ty, tz, qx, qy, qz, qw])]."""
    poses = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            v = [float(x) for x in line.split()]
            poses.append((v[0], v[1:]))
    return poses


@pytest.fixture(scope="session")
def sequence(tmp_path_factory):
    """A simulated tiny sequence, its cubes and poses as `dataset export`
    writes them (what `semradiff run` pushes, bit for bit), and
    `semradiff run` on it with the f32 model and the int8 blob."""
    d = tmp_path_factory.mktemp("seq")
    seq = d / "seq"
    cli("simulate", "--preset", "tiny", "--frames", SEQ_FRAMES, "--seed", SEQ_SEED, "--out", seq)
    cli("dataset", "export", "--data", seq, "--out", d / "cubes")
    runs = {}
    for name in ("tiny.safetensors", "tiny-int8.srb"):
        out = d / f"run-{name}"
        cli("run", "--model", MODELS / name, "--data", seq, "--seed", RUN_SEED, "--threads", "1",
            "--quiet", "--out", out)
        runs[name] = out
    cubes = [np.load(p) for p in sorted((d / "cubes").glob("*.npy"))]
    poses = [p for _, p in read_tum(d / "cubes" / "poses.tum")]
    assert len(cubes) == SEQ_FRAMES == len(poses)
    return {"dir": seq, "cubes": cubes, "poses": poses, "runs": runs, "tmp": d}
