"""How much does int8 cost? f32 vs int8 on a simulated sequence.

    python targets/python/examples/quant_accuracy.py [--frames 6] [--out sqnr.png]

Simulates a held-out tiny sequence, exports the bundled f32 model to int8,
runs ``semradiff.quant_check`` and prints the per-stage SQNR table and the
metric deltas (int8 - f32). With matplotlib installed it also saves a bar
chart of SQNR per stage (``--out``).
"""

import argparse
import sys
import tempfile
from pathlib import Path

import semradiff

ROOT = Path(__file__).resolve().parents[3]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=str(ROOT / "models" / "tiny.safetensors"))
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", default="sqnr_per_stage.png")
    a = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        seq = semradiff.simulate(Path(tmp) / "seq", preset="tiny", frames=a.frames, seed=a.seed)
        f32 = semradiff.Model.open(a.model)
        semradiff.export(f32, "int8", Path(tmp) / "model-int8.srb")
        report = semradiff.quant_check(f32, Path(tmp) / "model-int8.srb", seq)

    print(f"{'stage':<20} {'SQNR dB':>9} {'cosine':>10}")
    for layer in report["layers"]:
        sqnr = "exact" if layer["sqnr_db"] is None else f"{layer['sqnr_db']:.1f}"
        print(f"{layer['name']:<20} {sqnr:>9} {layer['cosine']:>10.6f}")
    print(f"final labels agree on {report['final_label_agreement']:.2f} % of "
          f"{report['shared_voxels']} shared voxels")
    print(f"\n{'tau (m)':<8} {'metric':<10} {'f32':>8} {'int8':>8} {'delta':>8}")
    for tau, (ref, q, d) in report["metrics"].items():
        for m in ("cd", "iou", "miou"):
            f = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
            print(f"{tau:<8} {m:<10} {f(ref[m]):>8} {f(q[m]):>8} {f(d[m]):>8}")

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("\nmatplotlib is not installed: no figure")
        return 0
    names = [l["name"] for l in report["layers"]]
    values = [l["sqnr_db"] if l["sqnr_db"] is not None else 0.0 for l in report["layers"]]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.bar(range(len(names)), values)
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("SQNR (dB), int8 vs f32")
    ax.set_title("int8 activation SQNR per backbone stage")
    fig.tight_layout()
    fig.savefig(a.out, dpi=120)
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
