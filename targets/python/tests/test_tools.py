"""export, quant_check, eval, simulate, mem: the command line's results as data."""

import json

import pytest

import semradiff
from conftest import MODELS, cli


def test_export_writes_the_blob_semradiff_export_writes(tmp_path):
    report = semradiff.export(MODELS / "tiny.safetensors", "int8", tmp_path / "py.srb")
    cli("export", "--weights", MODELS / "tiny.safetensors", "--dtype", "int8", "--out", tmp_path / "cli.srb",
        "--quiet")
    assert (tmp_path / "py.srb").read_bytes() == (tmp_path / "cli.srb").read_bytes()
    assert report["blob_bytes"] == (tmp_path / "py.srb").stat().st_size
    assert {t["dtype"] for t in report["tensors"]} >= {"int8", "f32"}
    m = semradiff.Model.open(tmp_path / "py.srb")
    assert m.kind == "blob" and m.precision == "int8"
    # From a Model (file or state dict) as well; force replaces.
    semradiff.export(semradiff.Model.open(MODELS / "tiny.safetensors"), "int8", tmp_path / "py.srb", force=True)
    assert (tmp_path / "py.srb").read_bytes() == (tmp_path / "cli.srb").read_bytes()


def test_quant_check_is_quant_check_json(sequence, tmp_path):
    js = tmp_path / "qc.json"
    cli("quant-check", "--weights", MODELS / "tiny.safetensors", "--blob", MODELS / "tiny-int8.srb",
        "--data", sequence["dir"], "--frames", "2", "--threads", "1", "--json", js)
    want = json.loads(js.read_text())
    got = semradiff.quant_check(str(MODELS / "tiny.safetensors"), str(MODELS / "tiny-int8.srb"),
                                sequence["dir"], frames=2)
    assert got == want
    assert [l["name"] for l in got["layers"]][0].startswith("stage1.")
    # A gate that fails is reported, not raised.
    gated = semradiff.quant_check(MODELS / "tiny.safetensors", semradiff.Model.open(MODELS / "tiny-int8.srb"),
                                  sequence["dir"], frames=2, min_label_agreement=100.1)
    assert any("below 100.1" in v for v in gated["violations"])


def test_mem_is_mem_json():
    r = cli("mem", "--model", MODELS / "tiny-int8.srb", "--json")
    assert semradiff.mem(MODELS / "tiny-int8.srb") == json.loads(r.stdout)
    r = cli("mem", "--preset", "ours-m", "--threads", "4", "--precision", "int8", "--json")
    assert semradiff.mem(preset="ours-m", threads=4, precision="int8") == json.loads(r.stdout)


def test_simulate_is_deterministic_and_eval_scores_it(tmp_path):
    a = semradiff.simulate(tmp_path / "a", frames=2, seed=5)
    cli("simulate", "--preset", "tiny", "--frames", "2", "--seed", "5", "--out", tmp_path / "b")
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert a == str(tmp_path / "a") and "sequence.json" in names
    for n in names:
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes(), n
    rows = semradiff.eval(MODELS / "tiny.safetensors", tmp_path / "a", edm_steps=0, score_warmup=True)
    js = tmp_path / "eval.json"
    cli("eval", "--model", MODELS / "tiny.safetensors", "--data", tmp_path / "a", "--edm-steps", "0",
        "--score-warmup", "--threads", "1", "--json", js)
    assert rows == json.loads(js.read_text())
    assert rows[0]["method"].startswith("CFAR")


def test_kernels_and_version():
    assert semradiff.kernels().startswith("kernels: ")
    assert semradiff.__version__ == "0.1.0"
