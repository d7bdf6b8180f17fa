"""backbone_run: the committed PyTorch goldens, and `semradiff backbone-run`'s bits."""

import json

import numpy as np
import pytest

import semradiff
from conftest import GOLDEN, cli, read_safetensors

STAGES = ["embedding", "enc0", "enc1", "enc2", "dec1", "dec0"]


@pytest.fixture(scope="module")
def golden():
    io, meta = read_safetensors(GOLDEN / "ptv3_tiny_io.safetensors")
    weights, _ = read_safetensors(GOLDEN / "ptv3_tiny_weights.safetensors")
    return io, json.loads(meta["config"]), weights


def assert_close(got, want, what):
    # tests/golden/README.md: |rust - ref| <= 1e-4 * max(1, |ref|).
    assert got.shape == want.shape, what
    bound = 1e-4 * np.maximum(1.0, np.abs(want))
    worst = np.max(np.abs(got - want) - bound)
    assert worst <= 0, f"{what}: exceeds the golden tolerance by {worst}"


def test_backbone_run_equals_the_goldens_stage_by_stage(golden):
    io, config, weights = golden
    out = semradiff.backbone_run(config, weights, io["grid_coord"], io["feat"], prefix="backbone.")
    assert_close(out["feat"], io["out.feat"], "feat")
    for s in STAGES:
        want = io[f"out.{s}.feat"]
        if s == "enc0" or s == "dec0" or s == "embedding":
            assert_close(out[f"{s}.feat"], want, s)
        else:
            # Pooled levels: rows matched by grid_coord (unique per level).
            got_rows = {tuple(c): i for i, c in enumerate(out[f"{s}.grid_coord"])}
            order = [got_rows[tuple(c)] for c in io[f"out.{s}.grid_coord"]]
            assert_close(out[f"{s}.feat"][order], want, s)
        if s != "embedding":
            assert sorted(map(tuple, out[f"{s}.grid_coord"])) == sorted(map(tuple, io[f"out.{s}.grid_coord"]))
            assert out[f"{s}.grid_coord"].dtype == np.int32


def test_backbone_run_is_bit_identical_to_the_command_line(golden, tmp_path):
    io, config, weights = golden
    cfg = tmp_path / "PTV3.json"
    cfg.write_text(json.dumps(config))
    cli("backbone-run", "--config", cfg, "--weights", GOLDEN / "ptv3_tiny_weights.safetensors",
        "--input", GOLDEN / "ptv3_tiny_io.safetensors", "--out", tmp_path / "out.safetensors",
        "--prefix", "backbone.", "--threads", "1")
    want, _ = read_safetensors(tmp_path / "out.safetensors")
    # From a path and from a state dict (int64 coordinates, as PyTorch has them).
    by_path = semradiff.backbone_run(config, GOLDEN / "ptv3_tiny_weights.safetensors", io["grid_coord"],
                                     io["feat"], prefix="backbone.", threads=2)
    by_dict = semradiff.backbone_run(config, weights, io["grid_coord"].astype(np.int64), io["feat"],
                                     prefix="backbone.")
    for out in (by_path, by_dict):
        assert sorted(out) == sorted(want)
        for k, v in want.items():
            assert out[k].dtype == v.dtype and out[k].tobytes() == v.tobytes(), k


def test_backbone_run_input_errors(golden):
    io, config, weights = golden
    with pytest.raises(semradiff.InputError, match=r"`feat` has dtype float64"):
        semradiff.backbone_run(config, weights, io["grid_coord"], io["feat"].astype(np.float64), prefix="backbone.")
    with pytest.raises(semradiff.InputError, match=r"`feat` has shape \[1511, 3\], expected \[1511, 2\]"):
        semradiff.backbone_run(config, weights, io["grid_coord"], np.zeros((1511, 3), np.float32),
                               prefix="backbone.")
    bad = io["feat"].copy()
    bad[2, 1] = np.nan
    with pytest.raises(semradiff.InputError, match=r"tensor `feat` holds NaN at flat index 5"):
        semradiff.backbone_run(config, weights, io["grid_coord"], bad, prefix="backbone.")
    with pytest.raises(semradiff.InputError, match=r"`grid_coord` must be a numpy.ndarray of an integer dtype"):
        semradiff.backbone_run(config, weights, io["grid_coord"].astype(np.float32), io["feat"], prefix="backbone.")
    big = io["grid_coord"].astype(np.int64)
    big[0, 0] = 2**40
    with pytest.raises(semradiff.InputError, match=r"holds 1099511627776 at flat index 0: outside int32"):
        semradiff.backbone_run(config, weights, big, io["feat"], prefix="backbone.")
    # Weights under the wrong prefix: every offending tensor named, a ModelError.
    with pytest.raises(semradiff.ModelError, match=r"Missing embedding.stem.conv.weight"):
        semradiff.backbone_run(config, weights, io["grid_coord"], io["feat"])
    with pytest.raises(semradiff.ModelError, match=r"config"):
        semradiff.backbone_run({**config, "enable_rpe": True}, weights, io["grid_coord"], io["feat"],
                               prefix="backbone.")
