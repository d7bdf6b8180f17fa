"""Every documented error path raises its exception with the runtime's message."""

import numpy as np
import pytest

import semradiff
from conftest import MODELS, cli


@pytest.fixture(scope="module")
def model():
    return semradiff.Model.open(MODELS / "tiny-int8.srb")


@pytest.fixture
def cube(model):
    return np.ones(model.cube_shape, dtype=np.float32)


IDENTITY = [0, 0, 0, 0, 0, 0, 1]


def test_the_hierarchy():
    for e in (semradiff.InputError, semradiff.ModelError, semradiff.ArenaTooSmall, semradiff.FileError):
        assert issubclass(e, semradiff.Error) and issubclass(e, Exception)


def test_model_files(tmp_path):
    with pytest.raises(semradiff.FileError, match="missing.srb"):
        semradiff.Model.open(tmp_path / "missing.srb")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(semradiff.ModelError, match="not a safetensors file or blob"):
        semradiff.Model.open(junk)
    with pytest.raises(semradiff.InputError, match="must be a path"):
        semradiff.Model.open(42)


def test_state_dicts(model):
    # A teacher-less (version 1) configuration: the issue 21 student alone.
    cfg = semradiff.Model.open(MODELS / "candidate" / "cd.safetensors").config
    with pytest.raises(semradiff.ModelError, match="config"):
        semradiff.Model.from_state_dict({"preset": "tiny"}, {})
    with pytest.raises(semradiff.InputError, match=r"`stage1.x` has dtype float64, expected float32"):
        semradiff.Model.from_state_dict(cfg, {"stage1.x": np.zeros(3)})
    # Weights that do not fit the configuration are found when a pipeline loads them.
    m = semradiff.Model.from_state_dict(cfg, {"stage1.x": np.zeros(3, np.float32)})
    with pytest.raises(semradiff.ModelError, match="loading the model"):
        semradiff.Pipeline(m)
    # A configuration that records an EDM teacher needs all of its tensors.
    bundled = semradiff.Model.open(MODELS / "tiny.safetensors").config
    with pytest.raises(semradiff.ModelError, match="the teacher's tensor set is partial"):
        semradiff.Model.from_state_dict(bundled, {"stage1.x": np.zeros(3, np.float32)})


def test_pipeline_arguments(model):
    with pytest.raises(semradiff.InputError, match="threads is 0"):
        semradiff.Pipeline(model, threads=0)
    with pytest.raises(semradiff.InputError, match='precision "f64"'):
        semradiff.Pipeline(model, precision="f64")
    with pytest.raises(semradiff.InputError, match="max_voxels is 1, must be between"):
        semradiff.Pipeline(model, max_voxels=1)
    with pytest.raises(semradiff.InputError, match="max_edm_steps is 0"):
        semradiff.Pipeline(model, max_edm_steps=0)


def test_arena_too_small(model):
    need = semradiff.Pipeline(model).arena_bytes
    with pytest.raises(semradiff.ArenaTooSmall, match=r"arena"):
        semradiff.Pipeline(model, arena_limit=need // 2)


def test_frames_and_poses(model, cube):
    pipe = semradiff.Pipeline(model)
    with pytest.raises(semradiff.InputError, match="inference: no frame has been pushed yet"):
        pipe.infer()
    with pytest.raises(semradiff.InputError, match=r"`cube` has shape \[2, 2, 2\], expected \[48, 32, 64\]"):
        pipe.push_frame(np.ones((2, 2, 2), np.float32), IDENTITY)
    with pytest.raises(semradiff.InputError, match=r"`cube` must be a numpy.ndarray of float32, got a list"):
        pipe.push_frame([1.0, 2.0], IDENTITY)
    bad = cube.copy()
    bad[0, 0, 5] = np.nan
    with pytest.raises(semradiff.InputError, match=r"the frame: .*NaN.*flat index 5"):
        pipe.push_frame(bad, IDENTITY)
    bad[0, 0, 5] = -1.0
    with pytest.raises(semradiff.InputError, match=r"flat index 5"):
        pipe.push_frame(bad, IDENTITY)
    with pytest.raises(semradiff.InputError, match="quaternion norm"):
        pipe.push_frame(cube, [0, 0, 0, 0, 0, 0, 2])
    with pytest.raises(semradiff.InputError, match="expected 7 values"):
        pipe.push_frame(cube, [0, 0, 0])
    with pytest.raises(semradiff.InputError, match="last row"):
        pipe.push_frame(cube, np.zeros((4, 4)))
    mirror = np.eye(4)
    mirror[0, 0] = -1
    with pytest.raises(semradiff.InputError, match="`pose`"):
        pipe.push_frame(cube, mirror)
    with pytest.raises(semradiff.InputError, match="not numeric"):
        pipe.push_frame(cube, ["a"] * 7)
    assert pipe.frames == 0  # nothing was pushed by a refused call
    pipe.push_frame(cube, IDENTITY)
    with pytest.raises(semradiff.InputError, match='sampler "dd"'):
        pipe.infer(sampler="dd")
    with pytest.raises(semradiff.InputError, match="max_edm_steps = 1"):
        pipe.infer(sampler="edm:4")
    pipe.reset()
    assert pipe.frames == 0


def test_tool_functions(tmp_path, model):
    with pytest.raises(semradiff.InputError, match='dtype "int4"'):
        semradiff.export(MODELS / "tiny.safetensors", "int4", tmp_path / "x.srb")
    with pytest.raises(semradiff.ModelError, match="is a blob"):
        semradiff.export(model, "int8", tmp_path / "x.srb")
    (tmp_path / "exists.srb").write_bytes(b"mine")
    with pytest.raises(semradiff.FileError, match="exists"):
        semradiff.export(MODELS / "tiny.safetensors", "int8", tmp_path / "exists.srb")
    assert (tmp_path / "exists.srb").read_bytes() == b"mine"
    with pytest.raises(semradiff.Error, match="no-such-dir"):
        semradiff.quant_check(MODELS / "tiny.safetensors", model, tmp_path / "no-such-dir")
    with pytest.raises(semradiff.InputError, match='preset "huge"'):
        semradiff.simulate(tmp_path / "s", preset="huge")
    with pytest.raises(semradiff.InputError, match="give model or preset"):
        semradiff.mem()
    with pytest.raises(semradiff.InputError, match='precision "i4"'):
        semradiff.mem(preset="tiny", precision="i4")


def test_edm_runs_the_teacher_and_refuses_a_model_without_one(tmp_path, cube):
    """edm:N runs the model's EDM teacher; without one it raises unless the
    student is asked for explicitly (not the paper's EDM baseline)."""
    for teacher in (False, True):
        path = tmp_path / f"m{int(teacher)}.safetensors"
        cli("init-model", "--preset", "tiny", "--seed", "3", "--out", path, *(["--with-teacher"] if teacher else []))
        pipe = semradiff.Pipeline(semradiff.Model.open(path), max_edm_steps=2)
        pipe.push_frame(cube, IDENTITY)
        if teacher:
            points, stats = pipe.infer(sampler="edm:2")
            assert stats["evaluations"] == 3
            student, _ = pipe.infer(sampler="edm:2", edm_on_student=True)
            assert not np.array_equal(points, student)  # the teacher's weights differ
        else:
            with pytest.raises(semradiff.ModelError, match="has none"):
                pipe.infer(sampler="edm:2")
            _, stats = pipe.infer(sampler="edm:2", edm_on_student=True)
            assert stats["evaluations"] == 3
