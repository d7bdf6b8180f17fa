#!/usr/bin/env bash
# The C API's CI check (one step of .ci/run; runnable alone from anywhere):
#
#   bash targets/capi/ci.sh
#
# 1. simulates a short tiny sequence, runs `semradiff run` on it (the int8
#    blob models/tiny-int8.srb, seed 7, one thread) and exports its cubes
#    and poses (`semradiff dataset export`);
# 2. installs the library for the host into a temporary prefix
#    (install.sh), builds the C example with pkg-config and the C++ one with
#    CMake, runs both and compares every PLY with `semradiff run`'s (cmp);
# 3. runs the C example under valgrind memcheck (2 frames: no error, no
#    definite or indirect leak) and an ASan + UBSan build of it linked
#    against the static library, and the file readers' test
#    (examples/c/sequence_io_test.c) under ASan + UBSan;
# 4. cross-builds the library, both examples and `semradiff` for
#    aarch64-unknown-linux-gnu, runs them under qemu-aarch64 (3 frames) and
#    compares the examples' PLYs with the aarch64 `semradiff run`'s. The
#    int8 blob's bits depend on the SIMD kernels (AVX2 vs NEON round the f32
#    softmax / GELU differently and int8 requantization amplifies it:
#    README.md "Deterministic", targets/README.md "Bit for bit"), so the
#    aarch64 files are compared with an aarch64 run, byte for byte; how many
#    also equal the x86_64 run's is printed, not required.
#
# Builds: everything in the `test` profile, whose dependencies `cargo test`
# and the aarch64 test steps of .ci/run compiled; install.sh builds the
# capi crate (and the tools library it uses, in the feature set of a
# `-p` build), `semradiff` is then only linked on top. Every temporary file
# lives in one directory, removed on exit.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
cd "$root"

frames=6
cross_frames=3
seed=7
model=models/tiny-int8.srb
jetson=aarch64-unknown-linux-gnu
qemu=(qemu-aarch64 -L /usr/aarch64-linux-gnu)
target_dir=${CARGO_TARGET_DIR:-$root/target}

work=$(mktemp -d "${TMPDIR:-/tmp}/semradiff-capi-ci.XXXXXX")
trap 'rm -rf "$work"' EXIT

t_start=$SECONDS
t_last=$SECONDS
phase() {
    printf -- '-- %s (%ds since the last phase, %ds in all)\n' "$1" "$((SECONDS - t_last))" "$((SECONDS - t_start))"
    t_last=$SECONDS
}

# same_plys REF OUT N: OUT holds exactly NNNNNN.ply for 0..N-1, each
# byte-identical to REF's.
same_plys() {
    local ref=$1 out=$2 n=$3 i name
    local got
    got=$(find "$out" -maxdepth 1 -name '*.ply' | wc -l)
    if [ "$got" -ne "$n" ]; then
        echo "error: $out holds $got PLY files, expected $n" >&2
        return 1
    fi
    for ((i = 0; i < n; i++)); do
        name=$(printf '%06d.ply' "$i")
        cmp "$ref/$name" "$out/$name"
    done
    echo "ok: $n PLY files in $out are byte-identical to semradiff run's"
}

c_flags=(-std=c99 -Wall -Wextra -Werror -pedantic)
c_sources=("$here/examples/c/run_sequence.c" "$here/examples/c/sequence_io.c")

# ---------------------------------------------------------------- 1. reference
bash "$here/install.sh" --profile test "$work/prefix"
cargo build -p semradiff-tools --profile test --bin semradiff
tool="$target_dir/debug/semradiff"
phase "library installed and semradiff built (host)"

"$tool" simulate --preset tiny --frames "$frames" --seed 3 --out "$work/seq" >/dev/null
"$tool" run --model "$model" --data "$work/seq" --seed "$seed" --threads 1 --quiet --out "$work/ref"
"$tool" dataset export --data "$work/seq" --out "$work/cubes"
"$tool" dataset export --data "$work/seq" --out "$work/cubes-2" --frames 2
"$tool" dataset export --data "$work/seq" --out "$work/cubes-$cross_frames" --frames "$cross_frames"
phase "sequence simulated, run and exported"

# ---------------------------------------------------------------- 2. x86_64
export PKG_CONFIG_PATH="$work/prefix/lib/pkgconfig"
libdir=$(pkg-config --variable=libdir semradiff)
mkdir -p "$work/bin" "$work/out-c" "$work/out-cpp" "$work/out-valgrind" "$work/out-asan"
# shellcheck disable=SC2046 # pkg-config prints several words on purpose
cc "${c_flags[@]}" -O2 -o "$work/bin/run_sequence" "${c_sources[@]}" \
    $(pkg-config --cflags --libs semradiff) -Wl,-rpath,"$libdir"
"$work/bin/run_sequence" "$model" "$work/cubes" "$work/out-c" "$seed"
same_plys "$work/ref" "$work/out-c" "$frames"

cmake -S "$here/examples/cpp" -B "$work/build-cpp" -DCMAKE_PREFIX_PATH="$work/prefix" \
    -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$work/build-cpp" -j 2 >/dev/null
"$work/build-cpp/run_sequence_cpp" "$model" "$work/cubes" "$work/out-cpp" "$seed"
same_plys "$work/ref" "$work/out-cpp" "$frames"
phase "C (pkg-config) and C++ (CMake) examples match semradiff run"

# ---------------------------------------------------------------- 3. memory checks
valgrind --quiet --error-exitcode=9 --leak-check=full --errors-for-leak-kinds=definite,indirect \
    "$work/bin/run_sequence" "$model" "$work/cubes-2" "$work/out-valgrind" "$seed"
same_plys "$work/ref" "$work/out-valgrind" 2
phase "valgrind memcheck: no error, no leak"

# Static link: the archive itself, then what Rust's staticlib needs.
static_libs=$(pkg-config --static --libs-only-l semradiff)
static_libs=${static_libs//-lsemradiff/}
# shellcheck disable=SC2046,SC2086
cc "${c_flags[@]}" -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer \
    -o "$work/bin/run_sequence_asan" "${c_sources[@]}" $(pkg-config --cflags semradiff) \
    "$libdir/libsemradiff.a" $static_libs
export ASAN_OPTIONS=detect_leaks=1 UBSAN_OPTIONS=print_stacktrace=1
"$work/bin/run_sequence_asan" "$model" "$work/cubes" "$work/out-asan" "$seed"
same_plys "$work/ref" "$work/out-asan" "$frames"
# The readers on malformed files (every truncation, bad headers, bad lines).
cc "${c_flags[@]}" -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer \
    -o "$work/bin/sequence_io_test" "$here/examples/c/sequence_io_test.c" "$here/examples/c/sequence_io.c" \
    -I"$here/include"
mkdir -p "$work/scratch"
"$work/bin/sequence_io_test" "$work/scratch"
phase "ASan + UBSan build (static library) clean"

# ---------------------------------------------------------------- 4. aarch64
bash "$here/install.sh" --target "$jetson" --profile test "$work/prefix-aarch64"
cargo build -p semradiff-tools --profile test --bin semradiff --target "$jetson"
phase "library installed and semradiff built ($jetson)"

"${qemu[@]}" "$target_dir/$jetson/debug/semradiff" run --model "$model" --data "$work/seq" --frames "$cross_frames" \
    --seed "$seed" --threads 1 --quiet --out "$work/ref-aarch64"
# PKG_CONFIG_LIBDIR (not _PATH): only the aarch64 tree, never the host's .pc files.
cross_pc() { PKG_CONFIG_PATH="" PKG_CONFIG_LIBDIR="$work/prefix-aarch64/lib/pkgconfig" pkg-config "$@"; }
mkdir -p "$work/out-c-aarch64" "$work/out-cpp-aarch64"
# shellcheck disable=SC2046
aarch64-linux-gnu-gcc "${c_flags[@]}" -O2 -o "$work/bin/run_sequence_aarch64" "${c_sources[@]}" \
    $(cross_pc --cflags --libs semradiff) -Wl,-rpath,"$(cross_pc --variable=libdir semradiff)"
"${qemu[@]}" "$work/bin/run_sequence_aarch64" "$model" "$work/cubes-$cross_frames" "$work/out-c-aarch64" "$seed"
same_plys "$work/ref-aarch64" "$work/out-c-aarch64" "$cross_frames"

cmake -S "$here/examples/cpp" -B "$work/build-cpp-aarch64" -DCMAKE_BUILD_TYPE=Release \
    -DCMAKE_TOOLCHAIN_FILE="$here/cmake/aarch64-linux-gnu.cmake" -DCMAKE_PREFIX_PATH="$work/prefix-aarch64" >/dev/null
cmake --build "$work/build-cpp-aarch64" -j 2 >/dev/null
"${qemu[@]}" "$work/build-cpp-aarch64/run_sequence_cpp" "$model" "$work/cubes-$cross_frames" "$work/out-cpp-aarch64" "$seed"
same_plys "$work/ref-aarch64" "$work/out-cpp-aarch64" "$cross_frames"

equal=0
for ((i = 0; i < cross_frames; i++)); do
    name=$(printf '%06d.ply' "$i")
    if cmp -s "$work/ref/$name" "$work/ref-aarch64/$name"; then equal=$((equal + 1)); fi
done
echo "note: $equal of $cross_frames aarch64 (NEON) PLY files equal the x86_64 ($("$tool" --version | sed -n 's/^kernels: \([a-z0-9-]*\).*/\1/p')) run's byte for byte (SIMD int8 bits are ISA-dependent)"
phase "aarch64 C and C++ examples under qemu match the aarch64 semradiff run"

echo "C API checks passed in $((SECONDS - t_start)) s"
