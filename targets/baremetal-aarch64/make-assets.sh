#!/usr/bin/env bash
# Generates the firmware's inputs in assets/ (gitignored; nothing binary is
# committed):
#
#   assets/model.srb, model-f16.srb, model-int8.srb
#                      the `tiny` model (`semradiff init-model --seed 7`)
#                      exported as f32, f16 and int8 weight blobs
#   assets/cubes.f32le 5 radar cubes 48 x 32 x 64, f32 little-endian, in order
#   assets/poses.f64le their 5 poses, 7 f64 each (tx ty tz qx qy qz qw)
#   assets/gen/        the safetensors model and the simulated sequence
#                      (`semradiff simulate --preset tiny --frames 5 --seed 1`)
#
# Builds the `semradiff` CLI in the repository root (release; honours
# CARGO_TARGET_DIR; SEMRADIFF_CLI=PATH uses an existing binary instead) and
# this crate's host binary, which converts the sequence's `cube` tensors and
# poses.tum. Usage: bash make-assets.sh (from anywhere). Deterministic: the
# same sources give the same bytes.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
assets="$here/assets"
work="$assets/gen"
frames=5

if [ -n "${SEMRADIFF_CLI:-}" ]; then
    cli=$SEMRADIFF_CLI
else
    echo "== building the semradiff CLI (repository root)"
    (cd "$root" && cargo build --release -p semradiff-tools)
    cli="${CARGO_TARGET_DIR:-$root/target}/release/semradiff"
fi
[ -x "$cli" ] || { echo "error: semradiff CLI not found at $cli" >&2; exit 1; }

echo "== building the asset converter (semradiff-bm-host)"
(cd "$here" && cargo build --release --target-dir target --features host --bin semradiff-bm-host)
conv="$here/target/release/semradiff-bm-host"

rm -rf "$work"
mkdir -p "$work"
log="$work/make-assets.log"

echo "== model: init-model --preset tiny --seed 7, export f32 / f16 / int8"
"$cli" init-model --preset tiny --seed 7 --out "$work/M.safetensors" | tee -a "$log"
for dtype in f32 f16 int8; do
    name=model-$dtype.srb
    [ "$dtype" = f32 ] && name=model.srb
    rm -f "$assets/$name"
    # The per-tensor table goes to the log; the totals line is shown.
    "$cli" export --weights "$work/M.safetensors" --dtype "$dtype" --out "$assets/$name" >>"$log"
    grep -E '^[0-9]+ tensors:' "$log" | tail -n 1
done

echo "== sequence: simulate --preset tiny --frames $frames --seed 1"
"$cli" simulate --preset tiny --frames "$frames" --seed 1 --out "$work/seq" >>"$log"
tail -n 1 "$log"

echo "== cubes and poses -> raw little-endian"
"$conv" assets --seq "$work/seq" --frames "$frames" --out "$assets"
