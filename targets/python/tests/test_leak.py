"""No leak: 1 000 push / infer cycles on a small input keep the RSS flat."""

import os

import numpy as np

import semradiff
from conftest import MODELS

CYCLES = 1000
WARMUP = 50
# Growth allowed after the warm-up: 1 MiB over 950 cycles, so a leak of
# more than ~1.1 KB per cycle fails (the cube's C-order copy is 393 KiB,
# a stats dict about 1.5 KB, the points array with its header about
# 0.6 KB + 112 B); measured growth here is 0 to a few pages.
BOUND_BYTES = 1 << 20


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_rss_stays_flat_over_1000_push_infer_cycles():
    model = semradiff.Model.open(MODELS / "tiny-int8.srb")
    pipe = semradiff.Pipeline(model)
    rng = np.random.default_rng(0)
    shape = model.cube_shape
    # A small input: a weak floor with a grid of strong returns (about 900
    # voxels, 40 points per frame), in Fortran order so the copy path runs
    # every cycle too.
    cube = np.full(shape, 1e-3, dtype=np.float32)
    cube[::7, ::5, ::9] = rng.uniform(500.0, 1500.0, size=cube[::7, ::5, ::9].shape)
    cube = np.asfortranarray(cube)
    pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    total = 0
    for i in range(CYCLES):
        if i == WARMUP:
            start = rss_bytes()
        pose[0] = 0.1 * i
        pipe.push_frame(cube, pose)
        points, stats = pipe.infer(seed=i)
        total += len(points)
    growth = rss_bytes() - start
    print(f"RSS growth over {CYCLES - WARMUP} cycles: {growth} bytes ({total} points in all)")
    assert total > 0, "the input produced no points: the test would not exercise the output path"
    assert growth < BOUND_BYTES, f"RSS grew by {growth} bytes over {CYCLES - WARMUP} cycles"
