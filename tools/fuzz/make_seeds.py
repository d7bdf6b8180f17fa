#!/usr/bin/env python3
"""Writes the seeds of the `file_parsers` fuzz target (tools/fuzz/seeds/):
one small valid input per parser, each prefixed with the selector byte the
target reads first (see fuzz_targets/file_parsers.rs).

    python3 tools/fuzz/make_seeds.py [SEQUENCE_FRAME.safetensors]

Run from the repository root. Needs numpy and safetensors. The frame seed is
the first 4000 bytes of a dataset frame (`semradiff simulate` or `semradiff
demo` writes them); without one the existing seed is kept.
"""
import io
import json
import struct
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import save

OUT = Path("tools/fuzz/seeds")


def write(name: str, selector: int, data: bytes):
    (OUT / name).write_bytes(bytes([selector]) + data)


def metadata(path: str) -> dict:
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        return json.loads(f.read(n)).get("__metadata__", {})


class Cdr:
    """CDR little endian (XCDR1), as tools/src/io/ros/cdr.rs writes it."""

    def __init__(self):
        self.body = bytearray()

    def put(self, fmt: str, *v):
        size = struct.calcsize("<" + fmt.lstrip("0123456789")[0])
        self.body += bytes((-len(self.body)) % size)
        self.body += struct.pack("<" + fmt, *v)

    def string(self, s: str):
        self.put("I", len(s) + 1)
        self.body += s.encode() + b"\0"

    def header(self, sec: int, nanosec: int, frame: str):
        self.put("i", sec)
        self.put("I", nanosec)
        self.string(frame)

    def message(self) -> bytes:
        return b"\x00\x01\x00\x00" + bytes(self.body)


def ros_seeds():
    """Selector 10: the next byte picks the message type (0 RadarCube,
    1 PointCloud2, 2 TFMessage, 5 ParticipantEntitiesInfo with 16-byte gids)."""
    cube = Cdr()
    cube.header(0, 200000000, "radar")
    cube.string("tiny")
    for n in (1, 2, 2):
        cube.put("I", n)
    cube.put("I", 4)
    cube.put("4f", 0.0, 1.5, 2.0, 1e-3)
    write("ros_cube", 10, b"\x00" + cube.message())
    cloud = Cdr()
    cloud.header(1, 5, "radar")
    cloud.put("I", 1)
    cloud.put("I", 1)
    fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("label", 12, 6), ("rgb", 16, 7)]
    cloud.put("I", len(fields))
    for name, offset, datatype in fields:
        cloud.string(name)
        cloud.put("I", offset)
        cloud.put("B", datatype)
        cloud.put("I", 1)
    cloud.put("B", 0)
    cloud.put("I", 20)
    cloud.put("I", 20)
    cloud.put("I", 20)
    cloud.body += struct.pack("<3fI", 1.0, 2.0, 3.0, 4) + struct.pack("<I", 0xFF0000)
    cloud.put("B", 1)
    write("ros_cloud", 10, b"\x01" + cloud.message())
    tf = Cdr()
    tf.put("I", 1)
    tf.header(0, 0, "world")
    tf.string("radar")
    tf.put("7d", 1.0, 2.0, 3.0, 0.0, 0.0, 0.6, 0.8)
    write("ros_tf", 10, b"\x02" + tf.message())
    graph = Cdr()
    graph.body += bytes(range(16))  # the participant's gid (Jazzy: char[16])
    graph.put("I", 1)
    graph.string("/")
    graph.string("semradiff")
    graph.put("I", 1)
    graph.body += bytes(range(16, 32))
    graph.put("I", 1)
    graph.body += bytes(range(32, 48))
    write("ros_graph", 10, b"\x05" + graph.message())


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    b = io.BytesIO()
    np.save(b, np.arange(12, dtype=np.float32).reshape(3, 4))
    write("npy_f32", 0, b.getvalue())
    write("tum", 1, b"# t x y z qx qy qz qw\n0.0 1 2 3 0 0 0 1\n0.1 1.5 2 3 0 0 0.7071068 0.7071068\n")
    write("ply_ascii", 2, b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
          b"property float z\nproperty uchar label\nend_header\n0 0 0 1\n1 2 3 2\n")
    write("raw_sidecar", 3, json.dumps({"shape": [4, 3, 5], "dtype": "f32", "order": "C"}).encode())
    model_cfg = metadata("models/tiny.safetensors")["semradiff.model"]
    write("sensor_json", 4, json.dumps(json.loads(model_cfg)["preprocess"]).encode())
    write("model_config", 5, model_cfg.encode())
    write("ptv3_config", 6, metadata("tests/golden/ptv3_tiny_io.safetensors")["config"].encode())
    if len(sys.argv) > 1:
        write("frame_head", 7, Path(sys.argv[1]).read_bytes()[:4000])
    st = save({"stage1.embedding.stem.conv.weight": np.zeros((2, 2), np.float32)},
              metadata={"semradiff.model": model_cfg})
    write("model_file", 8, st)
    write("blob", 9, Path("quant/fuzz/seeds/small.srb").read_bytes())
    ros_seeds()


if __name__ == "__main__":
    main()
