#!/usr/bin/env bash
# The Python package's CI check (one step of .ci/run; runnable alone from anywhere):
#
#   bash targets/python/ci.sh
#
# 1. creates a virtual environment and installs maturin, numpy and pytest
#    from the package registry (no torch: the examples skip without it);
# 2. builds the x86_64 wheel in the settings of the `test` profile
#    (optimised, debug assertions on), so every dependency is the one
#    `cargo test` already compiled instead of a second, release build of the
#    workspace; installs it and runs the pytest suite (targets/python/tests)
#    against the `semradiff` command line built in the same profile;
# 3. cross-builds the aarch64 (manylinux, abi3) wheel with the aarch64 cross
#    gcc (its `test`-profile dependencies are those the C API step built for
#    aarch64) and checks its tag and that its extension is an AArch64 ELF;
#    abi3 needs no aarch64 Python.
#
# maturin builds with `cargo rustc`, which turns `--profile test` into a
# test-harness build (an executable, not an extension). So the wheels are
# built in the `dev` profile with the one setting `test` adds to it
# (opt-level 2, the workspace's [profile.test]): cargo's fingerprints do not
# include a profile's name, and both profiles write target/debug, so the
# artifacts are shared.
#
# A release wheel is `maturin build --release` (README); CI does not build
# one (it would compile the workspace a second time). Every temporary file
# lives in one directory, removed on exit.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
cd "$root"

target_dir=${CARGO_TARGET_DIR:-$root/target}
jetson=aarch64-unknown-linux-gnu
python=${PYTHON:-python3}

work=$(mktemp -d "${TMPDIR:-/tmp}/semradiff-python-ci.XXXXXX")
trap 'rm -rf "$work"' EXIT

t_start=$SECONDS
t_last=$SECONDS
phase() {
    printf -- '-- %s (%ds since the last phase, %ds in all)\n' "$1" "$((SECONDS - t_last))" "$((SECONDS - t_start))"
    t_last=$SECONDS
}

# ---------------------------------------------------------------- 1. venv
"$python" -m venv "$work/venv"
# shellcheck disable=SC1091
. "$work/venv/bin/activate"
python -m pip install --quiet --disable-pip-version-check "maturin>=1.9.4,<2" numpy pytest
python -m pip --version
maturin --version
phase "virtual environment with maturin, numpy, pytest"

# ---------------------------------------------------------------- 2. x86_64 wheel + pytest
cargo build -p semradiff-tools --bin semradiff --profile test
wheel_profile=(env CARGO_PROFILE_DEV_OPT_LEVEL=2 maturin build --profile dev --manifest-path "$here/Cargo.toml")
"${wheel_profile[@]}" --out "$work/wheels"
python -m pip install --quiet --disable-pip-version-check "$work"/wheels/semradiff-*.whl
phase "x86_64 wheel (test-profile settings) built and installed"

# From the tests' directory: `import semradiff` is the installed wheel,
# never the source tree's python/semradiff (which has no native module).
(cd "$here/tests" && SEMRADIFF_CLI="$target_dir/debug/semradiff" python -m pytest -q -p no:cacheprovider .)
phase "pytest"

# ---------------------------------------------------------------- 3. aarch64 wheel
CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc \
    "${wheel_profile[@]}" --target "$jetson" --out "$work/wheels-aarch64"
wheel=$(find "$work/wheels-aarch64" -name 'semradiff-*.whl' | head -n1)
name=$(basename "$wheel")
echo "aarch64 wheel: $name"
case "$name" in
*-cp39-abi3-manylinux*aarch64.whl) ;;
*)
    echo "error: $name is not an abi3 (cp39) manylinux aarch64 wheel" >&2
    exit 1
    ;;
esac
python - "$wheel" "$work/so" <<'PY'
import sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z:
    so = [n for n in z.namelist() if n.startswith("semradiff/_native") and n.endswith(".so")]
    assert so == ["semradiff/_native.abi3.so"], so
    assert "semradiff/__init__.pyi" in z.namelist() and "semradiff/py.typed" in z.namelist()
    open(sys.argv[2], "wb").write(z.read(so[0]))
PY
machine=$(readelf -h "$work/so" | sed -n 's/^ *Machine: *//p')
echo "extension module: $machine"
[ "$machine" = "AArch64" ] || {
    echo "error: the aarch64 wheel's extension is a $machine ELF" >&2
    exit 1
}
phase "aarch64 wheel cross-built (tag and ELF checked)"
