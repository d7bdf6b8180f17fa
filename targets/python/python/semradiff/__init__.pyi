"""Type stubs of the semradiff package (the native module semradiff._native)."""

import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

PathLike = Union[str, "os.PathLike[str]"]
#: 7 values (tx, ty, tz, qx, qy, qz, qw) or a 4x4 world_from_radar matrix.
PoseLike = Union[Sequence[float], npt.ArrayLike]

POINT_DTYPE: np.dtype
CLASS_NAMES: Dict[int, str]

class Error(Exception):
    """Base of every error semradiff raises."""

class InputError(Error):
    """A bad argument: array dtype / shape / values, pose, sampler, no frame yet."""

class ModelError(Error):
    """A bad model: configuration, or weights that do not fit it."""

class ArenaTooSmall(Error):
    """The arena (``arena_limit``) cannot hold what the plan needs."""

class FileError(Error):
    """A file or directory: missing, unreadable, refused output path."""

class Model:
    """A Sem-RaDiff model (both stages and the pre-processing configuration)."""

    @staticmethod
    def open(path: PathLike) -> "Model":
        """An f32 safetensors model or a weight blob (detected from its bytes)."""
    @staticmethod
    def from_state_dict(config: Mapping[str, Any], state_dict: Mapping[str, Any]) -> "Model":
        """A model from ``Model.config``-style dict and ``{name: ndarray}`` (float32 / float16)."""
    @property
    def config(self) -> Dict[str, Any]:
        """The configuration (the ``semradiff.model`` metadata) as a dict."""
    @property
    def preset(self) -> str: ...
    @property
    def kind(self) -> str:
        """``"safetensors"`` or ``"blob"``."""
    @property
    def precision(self) -> str:
        """The model's own precision: ``"f32"``, ``"f16"`` or ``"int8"``."""
    @property
    def cube_shape(self) -> Tuple[int, int, int]:
        """``(R, E, A)``: range, elevation, azimuth bins of a frame's cube."""
    @property
    def max_voxels(self) -> int:
        """M: the most Stage I voxels per inference."""

class Pipeline:
    """The Sem-RaDiff pipeline on its own arena (pre-processing ring, Stage I, Stage II)."""

    def __init__(
        self,
        model: Model,
        threads: int = 1,
        precision: Optional[str] = None,
        max_voxels: Optional[int] = None,
        max_edm_steps: int = 1,
        arena_limit: Optional[int] = None,
    ) -> None: ...
    def push_frame(self, cube: npt.NDArray[np.float32], pose: PoseLike) -> None:
        """Push one float32 ``[R, E, A]`` cube of linear power and its world_from_radar pose."""
    def infer(
        self, seed: int = 0, sampler: Optional[str] = None, edm_on_student: bool = False
    ) -> Tuple[np.ndarray, Dict[str, Any]]:
        """``(points [N] of POINT_DTYPE, stats)``; stats: M, L, N, frames, evaluations, ms."""
    def reset(self) -> None:
        """Forget every frame."""
    @property
    def frames(self) -> int: ...
    @property
    def arena_bytes(self) -> int:
        """Exact arena bytes of the plan."""
    @property
    def plan(self) -> Dict[str, Any]:
        """The arena plan by phase (bytes), as ``semradiff mem --json``."""
    @property
    def precision(self) -> str: ...
    @property
    def threads(self) -> int: ...
    @property
    def cube_shape(self) -> Tuple[int, int, int]: ...

def backbone_run(
    config: Mapping[str, Any],
    weights: Union[Mapping[str, Any], PathLike],
    grid_coord: npt.NDArray[np.integer],
    feat: npt.NDArray[np.float32],
    precision: str = "f32",
    prefix: str = "",
    threads: int = 1,
    conv_layout: Optional[str] = None,
) -> Dict[str, np.ndarray]:
    """A PTv3 checkpoint on one point cloud: ``feat`` and every stage's ``*.feat`` / ``*.grid_coord``."""

def export(
    weights: Union[Model, PathLike], dtype: str, out: PathLike, fold_batch_norm: bool = True, force: bool = False
) -> Dict[str, Any]:
    """An f32 safetensors model -> a weight blob (``"f32"``, ``"f16"``, ``"int8"``)."""

def quant_check(
    weights: Union[Model, PathLike],
    blob: Union[Model, PathLike],
    data: PathLike,
    frames: Optional[int] = None,
    sampler: Optional[str] = None,
    seed: int = 0,
    threads: int = 1,
    int8_attention: bool = False,
    max_miou_drop: Optional[float] = None,
    min_label_agreement: Optional[float] = None,
    edm_on_student: bool = False,
) -> Dict[str, Any]:
    """The ``quant-check --json`` report of ``blob`` against ``weights`` on a sequence."""

def eval(
    model: PathLike,
    data: PathLike,
    int8: Optional[PathLike] = None,
    edm_steps: Optional[int] = None,
    frames: Optional[int] = None,
    score_warmup: bool = False,
    seed: int = 0,
    threads: int = 1,
    edm_on_student: bool = False,
) -> List[Dict[str, Any]]:
    """The paper's metric table (``semradiff eval --json`` rows)."""

def simulate(out: PathLike, preset: str = "tiny", frames: int = 20, seed: int = 1, force: bool = False) -> str:
    """A synthetic sequence directory (``semradiff simulate``); returns ``out``."""

def mem(
    model: Optional[PathLike] = None,
    preset: Optional[str] = None,
    sensor: Optional[str] = None,
    threads: int = 1,
    precision: Optional[str] = None,
    max_edm_steps: int = 40,
    measure: bool = False,
) -> Dict[str, Any]:
    """The arena plan by phase (``semradiff mem --json``)."""

def kernels() -> str:
    """The kernel set chosen for this process and the CPU features seen."""
