"""PyTorch reference of the Sem-RaDiff PTv3 backbone (see ../README.md).

Everything here is eval-mode, batch size 1, float32, single-threaded.
"""
import torch

torch.set_num_threads(1)

from . import serialization  # noqa: E402,F401
