#!/usr/bin/env bash
# The ROS 2 bag of `semradiff run --mcap` read by Foxglove's own MCAP reader
# and ROS 2 decoder (PyPI mcap-ros2-support; installed here if missing):
# every message decodes with the schemas the bag carries and every cloud
# equals the run's PLY points (check_bag.py). The node's DDS tests run in
# `cargo test --workspace` (tests/loopback.rs).
#
#   bash targets/ros2/ci.sh      (SEMRADIFF_CLI: the semradiff binary to use)
set -euo pipefail
cd "$(dirname "$0")/../.."

cli=${SEMRADIFF_CLI:-${CARGO_TARGET_DIR:-$PWD/target}/debug/semradiff}
if ! python3 -m pip --version >/dev/null 2>&1; then
    # A fresh Debian machine (CI runs as root) may lack pip.
    env DEBIAN_FRONTEND=noninteractive apt-get update
    env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3-pip
fi
if ! python3 -c 'import mcap_ros2.reader' 2>/dev/null; then
    python3 -m pip install --quiet mcap-ros2-support ||
        python3 -m pip install --quiet --break-system-packages mcap-ros2-support
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$cli" simulate --preset tiny --frames 6 --seed 3 --out "$tmp/seq" >/dev/null
"$cli" run --model models/tiny-int8.srb --data "$tmp/seq" --out "$tmp/run" --mcap --quiet --threads 2 | tail -n 1
python3 targets/ros2/check_bag.py "$tmp/run"
