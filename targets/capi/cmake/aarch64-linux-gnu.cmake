# CMake toolchain file: cross-compile for aarch64 Linux (Jetson-class) with
# Debian's aarch64-linux-gnu-gcc / -g++ and the arm64 glibc they link
# against (/usr/aarch64-linux-gnu; a Jetson sysroot: set SEMRADIFF_SYSROOT).
#
#   cmake -S APP -B build -DCMAKE_TOOLCHAIN_FILE=targets/capi/cmake/aarch64-linux-gnu.cmake \
#         -DCMAKE_PREFIX_PATH=PREFIX-of-the-aarch64-install
#
# Run the result on x86_64 with `qemu-aarch64 -L /usr/aarch64-linux-gnu ./app`.

set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR aarch64)

set(CMAKE_C_COMPILER aarch64-linux-gnu-gcc)
set(CMAKE_CXX_COMPILER aarch64-linux-gnu-g++)

if(DEFINED ENV{SEMRADIFF_SYSROOT})
  set(CMAKE_SYSROOT "$ENV{SEMRADIFF_SYSROOT}")
endif()

# Programs come from the host, libraries and headers from the target; a
# package (semradiff's own install prefix) may live anywhere, as
# CMAKE_PREFIX_PATH names it.
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE BOTH)
