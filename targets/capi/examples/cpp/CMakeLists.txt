# The C++ example against an installed semradiff:
#
#   cmake -S targets/capi/examples/cpp -B build-cpp -DCMAKE_PREFIX_PATH=PREFIX
#   cmake --build build-cpp
#   build-cpp/run_sequence_cpp models/tiny-int8.srb DIR OUTDIR [SEED] [SAMPLER]
#
# Cross (aarch64): add -DCMAKE_TOOLCHAIN_FILE=targets/capi/cmake/aarch64-linux-gnu.cmake
# and point CMAKE_PREFIX_PATH at the aarch64 install.
cmake_minimum_required(VERSION 3.16)
project(semradiff_cpp_example LANGUAGES C CXX)

set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)

find_package(semradiff CONFIG REQUIRED)

# The file formats are the C example's, so both write the same bytes.
add_executable(run_sequence_cpp main.cpp ../c/sequence_io.c)
target_include_directories(run_sequence_cpp PRIVATE ../c)
target_link_libraries(run_sequence_cpp PRIVATE semradiff::semradiff)
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  target_compile_options(run_sequence_cpp PRIVATE -Wall -Wextra -Werror -pedantic)
endif()
