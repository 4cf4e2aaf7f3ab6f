"""PowerBEV (IJCAI 2023) inference engine, in-process: camera-only BEV instance prediction.

Arrays are numpy arrays or anything ``numpy.ascontiguousarray`` accepts (torch CPU tensors through
``__array__``); a float32 C-contiguous input is read without a conversion. Compute releases the
GIL. Bad input raises ``ValueError`` (the message names the tensor / camera), internal failures
``RuntimeError``.
"""
from __future__ import annotations

import os
from typing import Any, Optional, Sequence, Tuple, TypedDict, Union

import numpy as np
import numpy.typing as npt

__version__: str

ArrayLike = Union[npt.ArrayLike, Any]


class Trajectory(TypedDict):
    id: int
    cells_per_frame: list[int]
    #: per frame: [col, row] mean cell, None where absent
    centroid_cells: list[Optional[list[float]]]
    #: per frame: [x forward, y left] metres in the present ego frame, None where absent
    centroid_m: list[Optional[list[float]]]


class PredictionDict(TypedDict):
    #: (B, T, 2, X, Y) float32 logits; frame 0 = t-1, 1 = t=0, then the future
    segmentation: np.ndarray
    #: (B, T, 2, X, Y) float32 backward centripetal flow, in cells
    instance_flow: np.ndarray
    #: (B, T, X, Y) int64 temporally consistent instance ids
    instance: np.ndarray
    #: per instance present at t=0 (for B > 1: one such list per batch item)
    trajectories: list[Trajectory]
    timings_ms: dict[str, Any]


class Engine:
    """A loaded PowerBEV model; share one across threads, keep a Stream per camera rig."""

    def __init__(
        self,
        weights: Union[str, os.PathLike[str]],
        device: str = "cpu",
        threads: int = 0,
        config: Union[str, os.PathLike[str], dict, None] = None,
        precision: str = "f32",
    ) -> None: ...
    @property
    def config(self) -> dict[str, Any]:
        """The configuration with the upstream keys (LIFT.X_BOUND, MODEL.ENCODER.NAME, ...)."""
    @property
    def cameras(self) -> list[str]:
        """Camera names in input order."""
    @property
    def precision(self) -> str:
        """The products' precision as they run here: "f32", "bf16" or "f16" ("f32" where the one
        asked for has no kernels: bf16 on a CPU without AMX or AVX512-BF16, f16 on any CPU)."""
    @property
    def bf16_kernel(self) -> Optional[str]:
        """The bf16 product kernel where bf16 is in effect on a CPU: "amx", "avx512bf16" or
        "portable" (POWERBEV_BF16_PORTABLE=1); None at f32 and on CUDA."""
    @property
    def grid(self) -> Tuple[int, int, int]:
        """(frames, x, y) of the outputs."""
    def predict(
        self,
        image: ArrayLike,
        intrinsics: ArrayLike,
        extrinsics: ArrayLike,
        future_egomotion: ArrayLike,
    ) -> PredictionDict:
        """Upstream's inputs: image (B, S, N, 3, H, W) normalised, intrinsics (B, S, N, 3, 3),
        extrinsics (B, S, N, 4, 4) camera-to-ego, future_egomotion (B, S, 6)."""
    def warm_up(self) -> None:
        """One forward on synthetic inputs, so the first frame runs at the steady speed."""

    def stream(self) -> Stream:
        """A new stream for raw frames."""


class Stream:
    """Raw-frame streaming: each push encodes only the new timestep's images."""

    def push(
        self,
        images: Union[Sequence[ArrayLike], ArrayLike],
        intrinsics: ArrayLike,
        cam_to_ego: ArrayLike,
        ego_to_world: ArrayLike,
    ) -> Optional[PredictionDict]:
        """images: per camera an (H, W, 3) uint8 RGB array at its own resolution; intrinsics
        (N, 3, 3) at that resolution; cam_to_ego (N, 4, 4); ego_to_world (4, 4) float64.
        None until the receptive field (3 frames) is filled."""
    def reset(self) -> None: ...
    def __len__(self) -> int: ...


def parity(case: Union[str, os.PathLike[str]], weights: Union[str, os.PathLike[str], None] = None) -> dict[str, Any]:
    """Runs the engine on an upstream golden case; the report of ``powerbev parity --json``."""


def load_rig(
    path: Union[str, os.PathLike[str]], engine: Engine
) -> Tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
    """A rig file for the engine's cameras: (the network inputs of its last S frames, as
    ``predict`` takes them; every frame raw, as ``Stream.push`` takes it)."""
