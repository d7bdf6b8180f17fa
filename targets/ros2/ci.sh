#!/usr/bin/env bash
# The ROS 2 side of CI, reusing the binaries `cargo test --workspace` built
# (target/debug/semradiff and semradiff-ros2):
# 1. the ROS 2 bag of `semradiff run --mcap` read by Foxglove's own MCAP
#    reader and ROS 2 decoder (PyPI mcap-ros2-support): every message decodes
#    with the schemas the bag carries and every cloud equals the run's PLY
#    points (check_bag.py);
# 2. the node against Eclipse Cyclone DDS (PyPI cyclonedds, the DDS of ROS 2's
#    rmw_cyclonedds_cpp), in a network namespace of its own: Cyclone feeds it
#    cubes and tf, reads its clouds (= run's bytes) and its ros_discovery_info
#    (tests/cyclone_interop.py).
# The node's RustDDS-only tests run in `cargo test --workspace`
# (tests/loopback.rs). The Python packages are pinned and installed if missing.
#
#   bash targets/ros2/ci.sh    (SEMRADIFF_CLI, SEMRADIFF_ROS2: the binaries to use)
set -euo pipefail
cd "$(dirname "$0")/../.."

target=${CARGO_TARGET_DIR:-$PWD/target}
cli=${SEMRADIFF_CLI:-$target/debug/semradiff}
node=${SEMRADIFF_ROS2:-$target/debug/semradiff-ros2}
for bin in "$cli" "$node"; do
    [ -x "$bin" ] || { echo "ci.sh: $bin missing (run cargo test --workspace first)" >&2; exit 1; }
done
if ! python3 -m pip --version >/dev/null 2>&1; then
    # A fresh Debian machine (CI runs as root) may lack pip.
    env DEBIAN_FRONTEND=noninteractive apt-get update
    env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends python3-pip
fi
pins=(mcap-ros2-support==0.6.0 cyclonedds==11.0.1)
if ! python3 -c 'import mcap_ros2.reader, cyclonedds.domain' 2>/dev/null; then
    python3 -m pip install --quiet "${pins[@]}" ||
        python3 -m pip install --quiet --break-system-packages "${pins[@]}"
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$cli" simulate --preset tiny --frames 6 --seed 3 --out "$tmp/seq" >/dev/null
"$cli" run --model models/tiny-int8.srb --data "$tmp/seq" --out "$tmp/run" --mcap --quiet --threads 2 | tail -n 1
python3 targets/ros2/check_bag.py "$tmp/run"
python3 targets/ros2/tests/cyclone_interop.py --node "$node" --cli "$cli" --model models/tiny-int8.srb
