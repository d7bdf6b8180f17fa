# One radar spherical power cube: linear power per (range, elevation,
# azimuth) bin, as the semradiff pipeline takes it (docs/preprocessing.md).
# The stamp is the time the cube was measured; frame_id is the radar frame
# (x forward, y left, z up), the frame the output point clouds are in.
std_msgs/Header header

# The sensor description the bins follow: a semradiff preset name (`tiny`,
# `paper`) or the name of the sensor JSON the node was configured with;
# empty when unknown. Informational: the node checks the shape below.
string sensor

# Bins per axis. power holds range_bins * elevation_bins * azimuth_bins
# values in row-major order [range][elevation][azimuth] (azimuth fastest).
uint32 range_bins
uint32 elevation_bins
uint32 azimuth_bins

# Linear (not dB) power, finite and non-negative, in the sensor's units.
float32[] power
