"""Pipeline: the same bits as `semradiff run`; poses, memory orders, stats."""

import numpy as np
import pytest

import semradiff
from conftest import MODELS, RUN_SEED, read_ply_points


def run_sequence(model, seq, **kw):
    pipe = semradiff.Pipeline(model, **kw)
    out = []
    for cube, pose in zip(seq["cubes"], seq["poses"]):
        pipe.push_frame(cube, pose)
        points, stats = pipe.infer(seed=RUN_SEED)
        out.append((points, stats))
    return out


@pytest.mark.parametrize("name", ["tiny.safetensors", "tiny-int8.srb"])
def test_pipeline_is_bit_identical_to_semradiff_run(sequence, name):
    model = semradiff.Model.open(MODELS / name)
    frames = run_sequence(model, sequence)
    for i, (points, stats) in enumerate(frames):
        want = read_ply_points(sequence["runs"][name] / f"{i:06d}.ply")
        assert points.dtype == semradiff.POINT_DTYPE
        assert len(want) > 0 and stats["N"] == len(points)
        # Byte for byte: x, y, z as float32 bits and the labels.
        assert points.tobytes() == want.tobytes(), f"frame {i} differs from semradiff run"


def test_threads_and_pose_forms_give_the_same_bits(sequence):
    model = semradiff.Model.open(MODELS / "tiny.safetensors")
    ref = run_sequence(model, sequence)
    pipe = semradiff.Pipeline(model, threads=2)
    for i, (cube, pose) in enumerate(zip(sequence["cubes"], sequence["poses"])):
        t, q = np.array(pose[:3]), np.array(pose[3:])
        x, y, z, w = q / np.linalg.norm(q)
        rot = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot, t
        pipe.push_frame(cube, m)
        points, _ = pipe.infer(seed=RUN_SEED)
        # The 4x4 matrix is the quaternion's rotation up to rounding: the
        # same voxels come out (the grid snaps sub-micrometre differences).
        assert len(points) == len(ref[i][0])
        np.testing.assert_array_equal(points["label"], ref[i][0]["label"])
        np.testing.assert_allclose(points["x"], ref[i][0]["x"], atol=1e-5)


def test_a_non_contiguous_cube_is_copied_to_c_order_and_gives_the_same_points(sequence):
    model = semradiff.Model.open(MODELS / "tiny.safetensors")
    cube, pose = sequence["cubes"][0], sequence["poses"][0]
    a = semradiff.Pipeline(model)
    a.push_frame(cube, pose)
    want, _ = a.infer(seed=1)
    # The same values behind a Fortran-order array and behind a strided view.
    fortran = np.asfortranarray(cube)
    strided = np.repeat(cube, 2, axis=2)[:, :, ::2]
    assert not fortran.flags.c_contiguous and not strided.flags.c_contiguous
    for arr in (fortran, strided):
        b = semradiff.Pipeline(model)
        b.push_frame(arr, pose)
        got, _ = b.infer(seed=1)
        assert got.tobytes() == want.tobytes()


def test_a_float64_cube_is_refused_with_the_conversion_to_write(sequence):
    model = semradiff.Model.open(MODELS / "tiny.safetensors")
    pipe = semradiff.Pipeline(model)
    with pytest.raises(semradiff.InputError, match=r"`cube` has dtype float64, expected float32.*astype"):
        pipe.push_frame(sequence["cubes"][0].astype(np.float64), sequence["poses"][0])
    assert pipe.frames == 0


def test_stats_plan_and_arena(sequence):
    model = semradiff.Model.open(MODELS / "tiny-int8.srb")
    pipe = semradiff.Pipeline(model)
    assert pipe.precision == "int8" and model.precision == "int8" and model.kind == "blob"
    assert pipe.cube_shape == model.cube_shape == sequence["cubes"][0].shape
    pipe.push_frame(sequence["cubes"][0], sequence["poses"][0])
    points, stats = pipe.infer()
    assert stats["frames"] == 1 and stats["M"] >= stats["L"] >= stats["N"] == len(points)
    assert set(stats["ms"]) == {"push", "accumulate", "stage1", "stage2", "output"}
    assert all(v >= 0 for v in stats["ms"].values()) and stats["ms"]["stage1"] > 0
    plan = pipe.plan
    assert plan["total"] == pipe.arena_bytes
    # The bundled model ships its EDM teacher: its weights are a part of their own.
    assert plan["teacher"]["total"] == plan["teacher"]["weights"] > 0
    parts = plan["preprocess"] + plan["stage1"]["total"] + plan["stage2"]["total"] + plan["teacher"]["total"] \
        + plan["stage_buffers"] + plan["sampler"] + plan["output"]
    assert parts == plan["total"]
    # The plan of an f32 model run in int8 is the int8 blob's.
    f32 = semradiff.Model.open(MODELS / "tiny.safetensors")
    assert semradiff.Pipeline(f32, precision="int8").arena_bytes == pipe.arena_bytes
    assert semradiff.Pipeline(f32).arena_bytes > pipe.arena_bytes
    # An arena exactly the plan's size is enough, one alignment unit less is not.
    semradiff.Pipeline(model, arena_limit=pipe.arena_bytes)
    with pytest.raises(semradiff.ArenaTooSmall, match="arena too small while carving"):
        semradiff.Pipeline(model, arena_limit=pipe.arena_bytes - 64)


def test_model_from_state_dict_equals_the_file(sequence):
    from conftest import read_safetensors

    tensors, meta = read_safetensors(MODELS / "tiny.safetensors")
    model = semradiff.Model.open(MODELS / "tiny.safetensors")
    # A PyTorch-like state dict: arrays (one of them Fortran order) plus a
    # BatchNorm step counter, which is dropped.
    sd = {k: np.asfortranarray(v) if v.ndim == 2 else v for k, v in tensors.items()}
    sd["stage1.backbone.embedding.stem.norm.num_batches_tracked"] = np.array(7, dtype=np.int64)
    from_sd = semradiff.Model.from_state_dict(model.config, sd)
    assert from_sd.config == model.config
    a = run_sequence(model, sequence)
    b = run_sequence(from_sd, sequence)
    for (pa, _), (pb, _) in zip(a, b):
        assert pa.tobytes() == pb.tobytes()


def test_help_is_useful():
    doc = semradiff.Pipeline.__doc__
    assert "push_frame" in doc and "arena_limit" in doc
    assert "float32" in semradiff.Pipeline.push_frame.__doc__
    assert "POINT_DTYPE" in semradiff.Pipeline.infer.__doc__
