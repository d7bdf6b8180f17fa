"""The examples run: compare_pytorch skips without torch, quant_accuracy prints its tables."""

import importlib.util
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run(name, *args):
    return subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True)


def test_compare_pytorch():
    r = run("compare_pytorch.py")
    assert r.returncode == 0, r.stderr
    if importlib.util.find_spec("torch") is None:
        assert "torch is not installed; skipping" in r.stdout
    else:
        assert "ok the 1e-4 golden tolerance" in r.stdout


def test_quant_accuracy(tmp_path):
    r = run("quant_accuracy.py", "--frames", "2", "--out", str(tmp_path / "sqnr.png"))
    assert r.returncode == 0, r.stderr
    assert "stage1.enc0" in r.stdout and "SQNR dB" in r.stdout and "final labels agree" in r.stdout
    assert "0.5      miou" in r.stdout
    has_mpl = importlib.util.find_spec("matplotlib") is not None
    assert (tmp_path / "sqnr.png").exists() == has_mpl
