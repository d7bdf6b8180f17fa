# semradiff-ros2 node parameters (`semradiff-ros2 node --params params.yaml`).
# Every key but `model` is optional; the values below are the defaults.
# Unknown keys are errors. The node prints the parameters it runs with.
# Any key can be overridden on the command line, after the file:
#   -p threads:=2 -p sampler:=edm:40 -p qos.input.depth:=4
# or ROS 2 style: --ros-args -p threads:=2 -r __node:=radar -r __ns:=/drone1 --

# Model file: f32 safetensors or exported blob (relative to this file).
model: ../../models/tiny-int8.srb
# Expected sensor: a preset (tiny, paper) or a sensor JSON file; the node
# refuses a model configured for another sensor. Empty: the model's own.
sensor: ""
# Sampler: cd (one step), cd:N, cd:S1,S2,..., edm:N. Empty: the model's.
sampler: ""
seed: 0
# Inference worker threads (the output is identical for any count).
threads: 1
# With an int8 blob: run the attention core in int8 too.
int8_attention: false
# edm:N on the distilled student with EDM preconditioning (a model without an
# EDM teacher needs it for edm:N; not the paper's EDM baseline).
edm_on_student: false
# ROS_DOMAIN_ID.
domain_id: 0
# The node in the ROS 2 graph (`ros2 node list` shows /namespace/node_name).
# The namespace names the node only: the topics below are absolute.
node_name: semradiff
namespace: /
# Layout of the graph message (ros_discovery_info): jazzy (Iron, Jazzy and
# later: 16-byte gids) or humble (24-byte gids).
ros_distro: jazzy
topics:
  cube: /semradiff/cube            # semradiff_msgs/msg/RadarCube
  tf: /tf                          # tf2_msgs/msg/TFMessage (world -> radar)
  pose: null                       # or a geometry_msgs/msg/PoseStamped topic
  points: /semradiff/points        # sensor_msgs/msg/PointCloud2 out
  detections: /semradiff/detections  # CFAR detections (PointCloud2, x y z); null: off
  diagnostics: /diagnostics        # diagnostic_msgs/msg/DiagnosticArray out
frames:
  world: world
  radar: radar
# ROS 2 sensor-data QoS by default: best effort, keep last 1, volatile.
qos:
  input: {reliability: best_effort, depth: 1}
  output: {reliability: best_effort, depth: 1}
# Cubes waiting for inference; when full the oldest is dropped and counted.
queue_depth: 1
# A cube takes the pose nearest to its stamp within this many milliseconds,
# waiting up to pose_wait_ms for it; else it is dropped and counted.
pose_tolerance_ms: 20.0
pose_wait_ms: 100
pose_history: 400
# Diagnostics after every frame, and at this period when idle.
diagnostics_period_ms: 1000
# Record a ROS 2 bag (MCAP) of every inferred cube, its pose, the clouds and
# the diagnostics after it (relative to this file); finished on SIGINT /
# SIGTERM; null: off.
record: null
