#!/usr/bin/env python3
"""semradiff-ros2 against Eclipse Cyclone DDS (PyPI `cyclonedds`, the C
library bundled), the DDS of ROS 2's tier-1 rmw_cyclonedds_cpp: an RTPS
implementation independent of RustDDS. Loopback only: the script re-runs
itself inside a network namespace of its own (`unshare --net`, only `lo`
up, multicast routed to it), as tests/loopback.rs does; needs root.

(a) Cyclone is the radar driver: it publishes the cubes and tf of
    `semradiff run --mcap`'s bag of a 6-frame `tiny` sequence (decoded by
    Cyclone's own CDR deserializer, re-encoded by its writer), with a NaN
    cube between frames 2 and 3, into a running `semradiff-ros2 node`, and
    subscribes to the node's clouds and diagnostics: every cloud equals the
    bag's byte for byte (points, detections), the NaN cube is counted, none
    is dropped, SIGTERM stops the node with exit code 0.
(b) Cyclone reads `ros_discovery_info`: the node's name and namespace (set
    on the command line: `--ros-args -p ... -r __ns:=...`), its participant
    gid and the gids of its readers and writers equal the GUIDs Cyclone
    discovered for them (DCPSParticipant / DCPSPublication /
    DCPSSubscription), in Jazzy's layout (16-byte gids) and, with
    `-p ros_distro:=humble` in a second node, Humble's (24 bytes, the last
    8 zero).

The ROS 2 types are IdlStruct classes under their ROS DDS names
(`sensor_msgs::msg::dds_::PointCloud2_`, topics `rt/<topic>`), XCDR1 as
ROS 2 uses. Every wait has a timeout; the node's process group is killed at
the end.

    python3 targets/ros2/tests/cyclone_interop.py --node BIN --cli BIN --model MODEL
"""

import argparse
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

IN_NETNS = "SEMRADIFF_CYCLONE_NETNS"
BUDGET_S = 240
# Cyclone on the namespace's `lo` only, multicast on (SPDP like RustDDS).
CYCLONE_XML = (
    "<CycloneDDS><Domain Id='any'><General><Interfaces>"
    "<NetworkInterface name='lo' multicast='true'/></Interfaces>"
    "<AllowMulticast>true</AllowMulticast></General></Domain></CycloneDDS>"
)
NODE_NAME, NAMESPACE = "semradiff_cyclone", "/interop"
STATUS_NAME = "semradiff-ros2: inference"


def in_own_netns():
    """Outside the namespace: re-runs this script in a new one and exits
    with its status. Inside: returns."""
    if os.environ.get(IN_NETNS):
        return
    script = ("ip link set lo up && ip link set lo multicast on && "
              "ip route add 224.0.0.0/4 dev lo && exec \"$0\" \"$@\"")
    cmd = ["timeout", "--signal=KILL", str(BUDGET_S), "unshare", "--net", "sh", "-c", script,
           sys.executable, os.path.abspath(__file__), *sys.argv[1:]]
    r = subprocess.run(cmd, env=dict(os.environ, **{IN_NETNS: "1"}))
    if r.returncode != 0:
        print(f"cyclone_interop: failed (exit {r.returncode}; if at the start: `unshare --net` needs root)",
              file=sys.stderr)
    sys.exit(r.returncode)


in_own_netns()
os.environ["CYCLONEDDS_URI"] = CYCLONE_XML

from cyclonedds.builtin import (BuiltinDataReader, BuiltinTopicDcpsParticipant,  # noqa: E402
                                BuiltinTopicDcpsPublication, BuiltinTopicDcpsSubscription)
from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import (array, bounded_str, float32, float64, int32, sequence,  # noqa: E402
                                  uint8, uint32)
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402
from mcap.reader import make_reader  # noqa: E402


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class RadarCube(IdlStruct, typename="semradiff_msgs::msg::dds_::RadarCube_"):
    header: Header
    sensor: str
    range_bins: uint32
    elevation_bins: uint32
    azimuth_bins: uint32
    power: sequence[float32]


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


@dataclass
class PointField(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
    name: str
    offset: uint32
    datatype: uint8
    count: uint32


@dataclass
class PointCloud2(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    header: Header
    height: uint32
    width: uint32
    fields: sequence[PointField]
    is_bigendian: bool
    point_step: uint32
    row_step: uint32
    data: sequence[uint8]
    is_dense: bool


@dataclass
class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
    key: str
    value: str


@dataclass
class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
    level: uint8
    name: str
    message: str
    hardware_id: str
    values: sequence[KeyValue]


@dataclass
class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
    header: Header
    status: sequence[DiagnosticStatus]


def graph_types(gid_bytes):
    """rmw_dds_common's graph message with `gid_bytes`-byte gids (Jazzy 16,
    Humble 24). `char[N]` is declared `uint8[N]`: the same CDR bytes."""

    @dataclass

    class Gid(IdlStruct, typename="rmw_dds_common::msg::dds_::Gid_"):
        data: array[uint8, gid_bytes]

    @dataclass

    class NodeEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::NodeEntitiesInfo_"):
        node_namespace: bounded_str[256]
        node_name: bounded_str[256]
        reader_gid_seq: sequence[Gid]
        writer_gid_seq: sequence[Gid]

    @dataclass

    class ParticipantEntitiesInfo(IdlStruct, typename="rmw_dds_common::msg::dds_::ParticipantEntitiesInfo_"):
        gid: Gid
        node_entities_info_seq: sequence[NodeEntitiesInfo]

    return ParticipantEntitiesInfo


def xcdr1(*policies):
    return Qos(*policies, Policy.DataRepresentation(use_cdrv0_representation=True))


RELIABLE = xcdr1(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(8),
                 Policy.Durability.Volatile)
# ros_discovery_info as rmw_cyclonedds_cpp reads it.
GRAPH = xcdr1(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(8),
              Policy.Durability.TransientLocal)


def wait_until(what, timeout_s, poll):
    """Calls `poll` until it returns something truthy; fails after `timeout_s`."""
    until = time.monotonic() + timeout_s
    while True:
        got = poll()
        if got:
            return got
        if time.monotonic() > until:
            sys.exit(f"cyclone_interop: timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def check(cond, msg):
    if not cond:
        sys.exit(f"cyclone_interop: FAILED: {msg}")


def bag_messages(path, topic):
    with open(path, "rb") as f:
        return [m.data for _, _, m in make_reader(f).iter_messages(topics=[topic])]


class Node:
    """`semradiff-ros2 node` in a process group of its own."""

    def __init__(self, argv, log_dir, tag):
        self.out = open(os.path.join(log_dir, f"{tag}.out"), "w+")
        self.err = open(os.path.join(log_dir, f"{tag}.err"), "w+")
        self.proc = subprocess.Popen(argv, stdout=self.out, stderr=self.err, start_new_session=True)

    def stop(self, timeout_s=20):
        """SIGTERM, then its exit code, stdout and stderr."""
        self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            code = None
        return code, self.read(self.out), self.read(self.err)

    @staticmethod
    def read(f):
        f.flush()
        f.seek(0)
        return f.read()

    def kill(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


def discovered(builtin_readers):
    """Cyclone's view of the remote endpoints: {participant: {(kind, topic): guid}}."""
    out = {}
    for kind, reader in builtin_readers:
        for s in reader.read(N=256):
            if getattr(s, "topic_name", None):
                out.setdefault(s.participant_key.bytes, {})[(kind, s.topic_name)] = s.key.bytes
    return out


def check_graph(dp, gid_bytes, domain_note):
    """(b): the node's ros_discovery_info against Cyclone's discovery."""
    info_type = graph_types(gid_bytes)
    reader = DataReader(dp, Topic(dp, "ros_discovery_info", info_type, qos=GRAPH), qos=GRAPH)
    info = wait_until(f"ros_discovery_info ({domain_note})", 60,
                      lambda: next(iter(reader.take(N=8)), None))
    check(len(info.node_entities_info_seq) == 1, f"one node: {info}")
    node = info.node_entities_info_seq[0]
    check((node.node_namespace, node.node_name) == (NAMESPACE, NODE_NAME),
          f"node {node.node_namespace} {node.node_name}")

    def gid(g):
        raw = bytes(g.data)
        check(len(raw) == gid_bytes and raw[16:] == bytes(gid_bytes - 16), f"gid layout {raw.hex()}")
        return raw[:16]

    participant = gid(info.gid)
    participants = {s.key.bytes for s in BuiltinDataReader(dp, BuiltinTopicDcpsParticipant).read(N=64)}
    check(participant in participants, f"participant gid {participant.hex()} not among Cyclone's {participants}")
    want_writers = {"rt/semradiff/points", "rt/semradiff/detections", "rt/diagnostics"}
    want_readers = {"rt/semradiff/cube", "rt/tf"}

    builtin = [("writer", BuiltinDataReader(dp, BuiltinTopicDcpsPublication)),
               ("reader", BuiltinDataReader(dp, BuiltinTopicDcpsSubscription))]

    def complete():
        ends = discovered(builtin).get(participant, {})
        topics = {(k, t) for k, t in ends}
        want = {("writer", t) for t in want_writers} | {("reader", t) for t in want_readers}
        return ends if want <= topics else None

    ends = wait_until("Cyclone's discovery of the node's endpoints", 30, complete)
    writers = {g for (k, t), g in ends.items() if k == "writer" and t != "ros_discovery_info"}
    readers = {g for (k, t), g in ends.items() if k == "reader"}
    check({gid(g) for g in node.writer_gid_seq} == writers,
          f"writer gids {[gid(g).hex() for g in node.writer_gid_seq]} != discovered {[g.hex() for g in writers]}")
    check({gid(g) for g in node.reader_gid_seq} == readers,
          f"reader gids {[gid(g).hex() for g in node.reader_gid_seq]} != discovered {[g.hex() for g in readers]}")
    print(f"cyclone_interop: ros_discovery_info ({domain_note}, {gid_bytes}-byte gids): node "
          f"{NAMESPACE}/{NODE_NAME}, participant {participant.hex()}, {len(writers)} writers and "
          f"{len(readers)} readers = Cyclone's discovery")


def node_argv(args, params, *extra):
    return [args.node, "node", "--params", params, "--ros-args", "-p", f"node_name:={NODE_NAME}",
            "-r", f"__ns:={NAMESPACE}", *extra, "--"]


def humble_graph(args, tmp):
    """(b) in Humble's layout: a node with -p ros_distro:=humble on domain 1."""
    params = os.path.join(tmp, "params.yaml")
    dp = DomainParticipant(1)
    node = Node(node_argv(args, params, "-p", "ros_distro:=humble", "-p", "domain_id:=1"), tmp, "humble")
    try:
        check_graph(dp, 24, "humble, domain 1")
        code, out, err = node.stop()
        check(code == 0, f"humble node exit {code}\n{out}\n{err}")
        check("ros_distro: humble" in out, out)
    finally:
        node.kill()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--node", required=True, help="the semradiff-ros2 binary")
    ap.add_argument("--cli", required=True, help="the semradiff binary")
    ap.add_argument("--model", required=True)
    ap.add_argument("--humble-in", help=argparse.SUPPRESS)  # the second run, in a process of its own
    args = ap.parse_args()
    if args.humble_in:
        humble_graph(args, args.humble_in)
        return
    deadline = time.monotonic() + BUDGET_S - 30
    with tempfile.TemporaryDirectory() as tmp:
        seq, run = os.path.join(tmp, "seq"), os.path.join(tmp, "run")
        subprocess.run([args.cli, "simulate", "--preset", "tiny", "--frames", "6", "--seed", "11", "--out", seq],
                       check=True, stdout=subprocess.DEVNULL)
        subprocess.run([args.cli, "run", "--model", args.model, "--data", seq, "--out", run, "--mcap",
                        "--quiet", "--threads", "1"], check=True, stdout=subprocess.DEVNULL)
        bag = os.path.join(run, "run.mcap")
        cubes = [RadarCube.deserialize(b) for b in bag_messages(bag, "/semradiff/cube")]
        tfs = [TFMessage.deserialize(b) for b in bag_messages(bag, "/tf")]
        want_points = bag_messages(bag, "/semradiff/points")
        want_detections = bag_messages(bag, "/semradiff/detections")
        check(len(cubes) == len(tfs) == len(want_points) == len(want_detections) == 6, "6 frames in run's bag")

        params = os.path.join(tmp, "params.yaml")
        with open(params, "w") as f:
            f.write(f"model: {os.path.abspath(args.model)}\nsensor: tiny\nthreads: 1\nqueue_depth: 8\n"
                    "diagnostics_period_ms: 200\nqos:\n  input: {reliability: reliable, depth: 8}\n"
                    "  output: {reliability: reliable, depth: 8}\n")
        dp = DomainParticipant(0)
        cube_w = DataWriter(dp, Topic(dp, "rt/semradiff/cube", RadarCube, qos=RELIABLE), qos=RELIABLE)
        tf_w = DataWriter(dp, Topic(dp, "rt/tf", TFMessage, qos=RELIABLE), qos=RELIABLE)
        points_r = DataReader(dp, Topic(dp, "rt/semradiff/points", PointCloud2, qos=RELIABLE), qos=RELIABLE)
        det_r = DataReader(dp, Topic(dp, "rt/semradiff/detections", PointCloud2, qos=RELIABLE), qos=RELIABLE)
        diag_r = DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray, qos=RELIABLE), qos=RELIABLE)
        node = Node(node_argv(args, params), tmp, "jazzy")
        try:
            wait_until("the node's cube subscription", 60, lambda: cube_w.get_matched_subscriptions())
            wait_until("the node's tf subscription", 10, lambda: tf_w.get_matched_subscriptions())
            wait_until("the node's first diagnostics", 30, lambda: diag_r.take(N=8))

            got_points, got_det, last_diag = [], [], [None]

            def collect():
                got_points.extend(points_r.take(N=16))
                got_det.extend(det_r.take(N=16))
                for d in diag_r.take(N=16):
                    last_diag[0] = d

            start = time.monotonic()
            for i in range(6):
                while time.monotonic() < start + i / 5.0:
                    collect()
                    time.sleep(0.005)
                tf_w.write(tfs[i])
                cube_w.write(cubes[i])
                if i == 2:
                    # Between frames 2 and 3: a cube with a NaN, and its pose.
                    bad, bad_tf = RadarCube.deserialize(cubes[i].serialize()), TFMessage.deserialize(tfs[i].serialize())
                    bad.header.stamp.nanosec += 100_000_000
                    bad_tf.transforms[0].header.stamp = bad.header.stamp
                    bad.power[5] = math.nan
                    tf_w.write(bad_tf)
                    cube_w.write(bad)

            def values():
                d = last_diag[0]
                s = next((s for s in (d.status if d else []) if s.name == STATUS_NAME), None)
                return {kv.key: kv.value for kv in s.values} if s else {}

            while len(got_points) < 6 or len(got_det) < 6 or values().get("frames") != "6":
                check(time.monotonic() < deadline, f"{len(got_points)} clouds, diagnostics {values()}")
                collect()
                time.sleep(0.005)

            # Byte for byte run's clouds: Cyclone's decoding of the node's
            # samples, re-encoded by Cyclone, is the bag's record.
            for i in range(6):
                for what, got, want in (("points", got_points, want_points), ("detections", got_det, want_detections)):
                    g, w = got[i], PointCloud2.deserialize(want[i])
                    check(g == w, f"frame {i} {what}: header/fields/points differ from semradiff run's")
                    check(bytes(g.data) == bytes(w.data), f"frame {i} {what}: data differ")
                    check(g.serialize() == want[i], f"frame {i} {what}: CDR bytes differ from run's bag")
            v = values()
            check((v.get("malformed_cubes"), v.get("queue_drops"), v.get("no_pose_drops")) == ("1", "0", "0"),
                  f"diagnostics {v}")
            print(f"cyclone_interop: 6 clouds and 6 detection clouds from Cyclone's cubes = semradiff run's "
                  f"bytes; diagnostics {', '.join(f'{k} {v[k]}' for k in ('frames', 'malformed_cubes', 'queue_drops'))}")

            check_graph(dp, 16, "jazzy, domain 0")
            code, out, err = node.stop()
            check(code == 0, f"node exit {code}\n{out}\n{err}")
            check(f"overrides: node_name:={NODE_NAME} namespace:={NAMESPACE}" in out, out)
            check(f"ROS 2 graph: node {NAMESPACE}/{NODE_NAME}" in out, out)
            check("stopped: 6 frames published, 0 queue drops, 0 without a pose, 1 malformed cubes" in out, out)
            check("power holds NaN at flat index 5" in err, err)
        finally:
            node.kill()

        # Humble's layout, in a process of its own (Cyclone's type registry
        # holds one Gid_ per process).
        r = subprocess.run([sys.executable, os.path.abspath(__file__), "--node", args.node, "--cli", args.cli,
                            "--model", args.model, "--humble-in", tmp], timeout=max(10, deadline - time.monotonic()))
        check(r.returncode == 0, "the Humble-layout run failed")
    print("cyclone_interop: all checks passed")


if __name__ == "__main__":
    main()
