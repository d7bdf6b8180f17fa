#!/usr/bin/env bash
# Builds the C API (package semradiff-capi) and installs it under PREFIX in
# the layout cargo-c's `cargo cinstall` produces, plus a CMake package:
#
#   bash targets/capi/install.sh [--target TRIPLE] [--profile PROFILE] PREFIX
#
#   PREFIX/include/semradiff/semradiff.h
#   PREFIX/lib/libsemradiff.a
#   PREFIX/lib/libsemradiff.so.X.Y.Z           soname libsemradiff.so.SOVER
#   PREFIX/lib/libsemradiff.so.SOVER -> libsemradiff.so.X.Y.Z
#   PREFIX/lib/libsemradiff.so       -> libsemradiff.so.SOVER
#   PREFIX/lib/pkgconfig/semradiff.pc
#   PREFIX/lib/cmake/semradiff/semradiffConfig.cmake, semradiffConfigVersion.cmake
#
# It runs `cargo build -p semradiff-capi --profile PROFILE [--target
# TRIPLE]` first. SOVER follows cargo-c: 0.0.P for 0.0.P, 0.M for
# 0.M.x, M from 1.0 on (0.1 for version 0.1.0); the crate's build.rs sets
# it, and this script checks it. TRIPLE defaults to the host (a Linux
# target: the .so and soname are ELF ones), PROFILE to release. The CMake
# files compute the prefix from their own location, so the tree can be
# moved; semradiff.pc names PREFIX as given (made absolute).
set -euo pipefail

usage() {
    echo "usage: bash targets/capi/install.sh [--target TRIPLE] [--profile PROFILE] PREFIX" >&2
    exit 2
}

target=""
profile="release"
prefix=""
while [ $# -gt 0 ]; do
    case $1 in
    --target) [ $# -ge 2 ] || usage; target=$2; shift 2 ;;
    --profile) [ $# -ge 2 ] || usage; profile=$2; shift 2 ;;
    -h | --help) usage ;;
    -*) echo "error: unknown option $1" >&2; usage ;;
    *) [ -z "$prefix" ] || usage; prefix=$1; shift ;;
    esac
done
[ -n "$prefix" ] || usage

mkdir -p "$prefix"
prefix=$(cd "$prefix" && pwd)
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
cd "$root"

# Version and soname version (cargo-c's rule).
version=$(cargo pkgid -p semradiff-capi | sed 's/.*[#@]//')
IFS=. read -r major minor patch <<<"${version%%[-+]*}"
if [ "$major" = 0 ] && [ "$minor" = 0 ]; then
    sover="0.0.$patch"
elif [ "$major" = 0 ]; then
    sover="0.$minor"
else
    sover="$major"
fi

# What Rust's staticlib needs from the system on linux-gnu, for
# Libs.private and the static CMake target: `rustc --print
# native-static-libs` gives this list for a std staticlib on
# x86_64- and aarch64-unknown-linux-gnu (rustc 1.95), and the crate's
# dependencies link no native library of their own.
libs_private="-lgcc_s -lutil -lrt -lpthread -lm -ldl -lc"

target_args=()
[ -z "$target" ] || target_args=(--target "$target")
cargo build -p semradiff-capi --profile "$profile" "${target_args[@]}"

case $profile in
dev | test) profile_dir=debug ;;
release | bench) profile_dir=release ;;
*) profile_dir=$profile ;;
esac
out="${CARGO_TARGET_DIR:-$root/target}${target:+/$target}/$profile_dir"
for f in libsemradiff.a libsemradiff.so; do
    [ -f "$out/$f" ] || { echo "error: $out/$f was not built" >&2; exit 1; }
done
soname=$(readelf -d "$out/libsemradiff.so" | sed -n 's/.*(SONAME).*\[\(.*\)\]/\1/p')
if [ "$soname" != "libsemradiff.so.$sover" ]; then
    echo "error: $out/libsemradiff.so has the soname '$soname', expected libsemradiff.so.$sover" >&2
    exit 1
fi

# The pointer size of the target, for the CMake version check.
case ${target:-$(rustc -vV | sed -n 's/^host: //p')} in
x86_64-* | aarch64-* | riscv64* | powerpc64* | s390x-*) sizeof_void_p=8 ;;
*) sizeof_void_p=4 ;;
esac

install -d "$prefix/include/semradiff" "$prefix/lib/pkgconfig" "$prefix/lib/cmake/semradiff"
install -m 644 "$here/include/semradiff.h" "$prefix/include/semradiff/semradiff.h"
install -m 644 "$out/libsemradiff.a" "$prefix/lib/libsemradiff.a"
install -m 755 "$out/libsemradiff.so" "$prefix/lib/libsemradiff.so.$version"
ln -sfn "libsemradiff.so.$version" "$prefix/lib/libsemradiff.so.$sover"
ln -sfn "libsemradiff.so.$sover" "$prefix/lib/libsemradiff.so"

fill() {
    sed -e "s|@PREFIX@|$prefix|g" \
        -e "s|@VERSION@|$version|g" \
        -e "s|@SOVER@|$sover|g" \
        -e "s|@SIZEOF_VOID_P@|$sizeof_void_p|g" \
        -e "s|@LIBS_PRIVATE@|$libs_private|g" \
        -e "s|@LIBS_PRIVATE_CMAKE@|$(sed -e 's/^-l//' -e 's/ -l/;/g' <<<"$libs_private")|g" \
        "$1" >"$2"
}
fill "$here/semradiff.pc.in" "$prefix/lib/pkgconfig/semradiff.pc"
fill "$here/cmake/semradiffConfig.cmake.in" "$prefix/lib/cmake/semradiff/semradiffConfig.cmake"
fill "$here/cmake/semradiffConfigVersion.cmake.in" "$prefix/lib/cmake/semradiff/semradiffConfigVersion.cmake"

echo "installed semradiff $version (soname libsemradiff.so.$sover, ${target:-host}, profile $profile) in $prefix"
