#!/usr/bin/env bash
# The tiny Sem-RaDiff pipeline on emulated bare-metal ARM, compared with the
# host build bit for bit:
#
#   1. make-assets.sh (unless --skip-assets): model blobs, 5 cubes, poses;
#   2. build the host twin (std, this machine's triple) and the firmware
#      (aarch64-unknown-none, release) for every case below;
#   3. boot each firmware under qemu-system-aarch64 (virt, Cortex-A72,
#      256 MiB, semihosting) with a timeout and compare its report with the
#      host's for the same blob:
#        f32          host (run-time ISA probe, e.g. AVX-512) vs firmware (NEON):
#                     `digest` and `inputs` lines must be equal
#        f32-generic  both forced onto the portable kernels: `digest`,
#                     `inputs` and `stage2-x` (the bits of Stage II's
#                     final floats) must be equal
#        f16          the f16 blob on the f16-weight kernels (exact widening,
#                     so the f32 case's bits): `digest` and `inputs` equal
#        int8         the int8 blob on the int8 kernels: `inputs` equal, the
#                     `digest` reported (per-ISA f32 rounding can move a
#                     requantized code, hence a label)
#        int8-generic the int8 blob on the portable kernels: `digest`,
#                     `inputs` and `stage2-x` must be equal
#   4. cross-check: `semradiff run` (which parses the blob's JSON
#      configuration) gives the same M, L, N and class counts on the last
#      frame as the firmware's `ModelConfig::preset("tiny")`.
#
# Exit status non-zero on any mismatch, build error, firmware error or
# timeout (QEMU_TIMEOUT seconds per boot, default 300). SEMRADIFF_CLI=PATH
# uses an existing `semradiff` binary (see make-assets.sh). Needs
# qemu-system-aarch64 (Debian: apt-get install qemu-system-arm) and the
# aarch64-unknown-none Rust target.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
timeout_s=${QEMU_TIMEOUT:-300}
skip_assets=0
for a in "$@"; do
    case $a in
        --skip-assets) skip_assets=1 ;;
        *) echo "usage: $0 [--skip-assets]" >&2; exit 2 ;;
    esac
done

if ! command -v qemu-system-aarch64 >/dev/null 2>&1; then
    echo "error: qemu-system-aarch64 not found (Debian / Ubuntu: apt-get install qemu-system-arm)" >&2
    exit 1
fi

t0=$SECONDS
if [ "$skip_assets" -eq 0 ]; then
    bash "$here/make-assets.sh"
fi
cli=${SEMRADIFF_CLI:-${CARGO_TARGET_DIR:-$root/target}/release/semradiff}

cd "$here"
out=target/bm-run
rm -rf "$out"
mkdir -p "$out"

echo "== building the host twin"
cargo build --release --target-dir target --features host --bin semradiff-bm-host
host=target/release/semradiff-bm-host

# build_fw CASE BLOB [FEATURES]: the firmware embedding assets/BLOB -> $out/CASE.elf
build_fw() {
    echo "== building the firmware: $1 (assets/$2${3:+, features $3})"
    SEMRADIFF_BM_MODEL=$2 cargo build --release --target-dir target --target aarch64-unknown-none \
        --bin semradiff-bm-fw ${3:+--features "$3"}
    cp target/aarch64-unknown-none/release/semradiff-bm-fw "$out/$1.elf"
}

# boot CASE: runs $out/CASE.elf under QEMU -> $out/CASE.qemu.txt; fails on a
# non-zero exit (firmware error 1, CPU exception 3, panic 101, timeout 124).
boot() {
    local rc=0
    timeout "$timeout_s" qemu-system-aarch64 -M virt -cpu cortex-a72 -m 256M -nographic -nic none \
        -semihosting -kernel "$out/$1.elf" </dev/null >"$out/$1.qemu.txt" 2>&1 || rc=$?
    cat "$out/$1.qemu.txt"
    if [ "$rc" -ne 0 ]; then
        [ "$rc" -eq 124 ] && echo "error: $1: QEMU timed out after ${timeout_s} s" >&2
        echo "error: $1: firmware exited with status $rc" >&2
        return 1
    fi
}

# host_run CASE ARGS...: the host twin's report -> $out/CASE.host.txt
host_run() {
    local case=$1
    shift
    "$host" digest --assets assets "$@" >"$out/$case.host.txt"
    cat "$out/$case.host.txt"
}

line() {
    local l
    l=$(grep -m1 "^$1 " "$2") || { echo "error: no '$1' line in $2" >&2; return 1; }
    printf '%s\n' "$l"
}

failed=0
# same CASE KEY...: the KEY lines of the host and QEMU reports must be equal.
same() {
    local case=$1 key a b
    shift
    for key in "$@"; do
        a=$(line "$key" "$out/$case.host.txt")
        b=$(line "$key" "$out/$case.qemu.txt")
        if [ "$a" = "$b" ]; then
            echo "ok    $case $key: $a"
        else
            echo "FAIL  $case $key differs:" >&2
            echo "        host: $a" >&2
            echo "        qemu: $b" >&2
            failed=1
        fi
    done
}

build_fw f32 model.srb
build_fw f32-generic model.srb generic-kernels
build_fw f16 model-f16.srb
build_fw int8 model-int8.srb
build_fw int8-generic model-int8.srb generic-kernels

t_build=$SECONDS
for c in f32 f32-generic f16 int8 int8-generic; do
    echo "== $c: host"
    case $c in
        f32) host_run f32 ;;
        f32-generic) host_run f32-generic --generic ;;
        f16) host_run f16 --model assets/model-f16.srb ;;
        int8) host_run int8 --model assets/model-int8.srb ;;
        int8-generic) host_run int8-generic --model assets/model-int8.srb --generic ;;
    esac
    echo "== $c: qemu-system-aarch64"
    boot "$c"
done
t_qemu=$SECONDS

echo "== comparison"
same f32 digest inputs
same f32-generic digest inputs stage2-x
same f16 digest inputs
same int8 inputs
same int8-generic digest inputs stage2-x
a=$(line digest "$out/int8.host.txt")
b=$(line digest "$out/int8.qemu.txt")
if [ "$a" = "$b" ]; then
    echo "info  int8 digest equal on both ISAs' SIMD kernels: $a"
else
    echo "info  int8 digest differs between the host's and NEON's SIMD kernels (expected: the int8 sums"
    echo "      are exact, but the f32 softmax / GELU rounding differs per ISA and the per-row"
    echo "      requantization of the next layer's input can move a code; int8-generic above is bit-exact)"
    echo "        host: $a"
    echo "        qemu: $b"
fi
a=$(line stage2-x "$out/f32.host.txt")
b=$(line stage2-x "$out/f32.qemu.txt")
if [ "$a" = "$b" ]; then
    echo "info  f32 stage2-x equal on both ISAs: $a"
else
    echo "info  f32 stage2-x differs between the host's and NEON's SIMD kernels (expected:"
    echo "      per-ISA softmax / GELU kernels round differently; the generic case above is bit-exact)"
fi
if [ "$(line digest "$out/f32.host.txt")" != "$(line digest "$out/f32.qemu.txt")" ] &&
    [ "$(line digest "$out/f32-generic.host.txt")" = "$(line digest "$out/f32-generic.qemu.txt")" ]; then
    echo "hint: the generic kernels agree, so the f32 difference comes from per-ISA kernel rounding" >&2
    echo "      flipping an argmax (see targets/README.md), not from the firmware" >&2
fi

echo "== cross-check with semradiff run (configuration parsed from the blob header)"
counts=$(line counts "$out/f32.qemu.txt")
digest=$(line digest "$out/f32.qemu.txt")
m=$(sed -n 's/.* M=\([0-9]*\) .*/\1/p' <<<"$counts")
l=$(sed -n 's/.* L=\([0-9]*\) .*/\1/p' <<<"$counts")
n=$(sed -n 's/.* N=\([0-9]*\) .*/\1/p' <<<"$counts")
cls=$(sed -n 's/.* class1=\([0-9]*\) class2=\([0-9]*\) class3=\([0-9]*\) class4=\([0-9]*\) .*/\1 \2 \3 \4/p' <<<"$digest")
want="M $m L $l N $n [$cls]"
"$cli" run --model assets/model.srb --data assets/gen/seq --seed 1 --threads 1 --quiet \
    --out "$out/cli-run" >"$out/cli-run.txt"
got=$(grep -m1 '^frame 4:' "$out/cli-run.txt" || true)
if [[ "$got" == "frame 4: $want |"* ]]; then
    echo "ok    semradiff run, frame 4: $want"
else
    echo "FAIL  semradiff run disagrees: want 'frame 4: $want', got '$got'" >&2
    failed=1
fi

echo "== time: $((t_build - t0))s assets and builds, $((t_qemu - t_build))s host + QEMU runs, $((SECONDS - t0))s total"
if [ "$failed" -ne 0 ]; then
    echo "bare-metal aarch64: MISMATCH (reports in $here/$out)" >&2
    exit 1
fi
echo "bare-metal aarch64: OK, $(line digest "$out/f32.qemu.txt")"
