"""semradiff: the Sem-RaDiff radar perception runtime (Rust) for Python.

Radar cubes and poses in, labelled 3D points out, with the same bits as the
``semradiff`` command line; numpy arrays in and out, the GIL released while
the runtime works. See ``help(semradiff.Pipeline)``, ``help(semradiff.Model)``
and targets/python/README.md.

    import semradiff
    model = semradiff.Model.open("models/tiny-int8.srb")
    pipe = semradiff.Pipeline(model)
    pipe.push_frame(cube, pose)              # float32 [R, E, A]; 7 values or 4x4
    points, stats = pipe.infer(seed=0)       # structured [N]: x, y, z, label
"""

from ._native import (  # noqa: F401
    ArenaTooSmall,
    Error,
    FileError,
    InputError,
    Model,
    ModelError,
    Pipeline,
    __version__,
    backbone_run,
    eval,
    export,
    kernels,
    mem,
    quant_check,
    simulate,
)

import numpy as _np

#: The dtype of ``Pipeline.infer``'s points: x, y, z (float32, metres, radar
#: frame: x forward, y left, z up) and label (uint8: 1 ground, 2 tree,
#: 3 pole, 4 wire), packed (13 bytes).
POINT_DTYPE = _np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])

#: Class names by label.
CLASS_NAMES = {0: "free", 1: "ground", 2: "tree", 3: "pole", 4: "wire"}

__all__ = [
    "ArenaTooSmall",
    "CLASS_NAMES",
    "Error",
    "FileError",
    "InputError",
    "Model",
    "ModelError",
    "POINT_DTYPE",
    "Pipeline",
    "__version__",
    "backbone_run",
    "eval",
    "export",
    "kernels",
    "mem",
    "quant_check",
    "simulate",
]
