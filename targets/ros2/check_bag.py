#!/usr/bin/env python3
"""Reads a bag written by `semradiff run --mcap` with Foxglove's own MCAP
reader and ROS 2 decoder (PyPI `mcap-ros2-support`, no ROS needed): an
implementation independent of semradiff's decodes every message with the
schemas the bag carries, and each /semradiff/points cloud holds exactly the
points of the run's NNNNNN.ply (x, y, z bit for bit, labels, class colours).

    python3 targets/ros2/check_bag.py RUN_DIR     (RUN_DIR/run.mcap, RUN_DIR/NNNNNN.ply)
"""
import struct
import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages

COLOURS = {1: 0x0000FF, 2: 0x00FF00, 3: 0xFFC0CB, 4: 0xFF0000}
TOPICS = ["/semradiff/cube", "/tf", "/semradiff/detections", "/semradiff/lidar_gt", "/semradiff/points"]


def ply_points(path: Path):
    """x, y, z (float32 bits), label of a binary PLY written by `run`."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    n = next(int(l.split()[2]) for l in header if l.startswith("element vertex"))
    props = [l.split()[-1] for l in header if l.startswith("property")]
    assert props == ["x", "y", "z", "label", "red", "green", "blue"], props
    rows = struct.iter_unpack("<3IB3B", data[end:end + n * 16])
    return [(x, y, z, label) for x, y, z, label, _, _, _ in rows]


def main():
    run = Path(sys.argv[1])
    bag = run / "run.mcap"
    with open(bag, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    counts = {}
    frame = 0
    for m in read_ros2_messages(str(bag)):
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
        if m.channel.topic != "/semradiff/points":
            continue
        c = m.ros_msg
        assert [(f.name, f.offset, f.datatype) for f in c.fields] == [
            ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("label", 12, 6), ("rgb", 16, 7)], c.fields
        got = []
        for x, y, z, label, rgb in struct.iter_unpack("<3III", bytes(c.data)):
            assert rgb == COLOURS[label], (frame, label, hex(rgb))
            got.append((x, y, z, label))
        want = ply_points(run / f"{frame:06d}.ply")
        assert got == want, f"frame {frame}: the bag's cloud differs from {frame:06d}.ply"
        frame += 1
    assert sum(counts.values()) == stats.message_count, (counts, stats.message_count)
    for t in TOPICS:
        assert counts.get(t) == frame and frame > 0, (t, counts)
    print(f"{bag}: {stats.message_count} messages decoded by mcap-ros2-support; "
          f"{frame} clouds equal the run's PLY files")


if __name__ == "__main__":
    main()
