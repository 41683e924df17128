"""The rendered sequence object; it satisfies :class:`gpa_adapt.data.FrameSequence`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

__all__ = ["SynthSequence"]


@dataclass
class SynthSequence:
    """A rendered sequence with exact ground truth.

    Attributes:
        images: ``(N, 3, H, W)`` float32 RGB in [0, 1].
        depth: ``(N, H, W)`` float32 metric z-depth; 0 where the pixel sees sky (no surface).
        dynamic_mask: ``(N, H, W)`` bool, True on pixels of independently moving objects
            (vehicles, pedestrians, snowflakes), i.e. where the static-scene assumption fails.
        poses: ``(N, 4, 4)`` **float64** camera-to-world, OpenCV axes (x right, y down, z forward),
            world = first camera (``poses[0]`` is the identity); on flat routes the road is the plane
            1.65 m below it, on routes with hills a height field 1.65 m below each camera.
        K: ``(3, 3)`` float32 intrinsics in pixels of ``images``.
        timestamps: ``(N,)`` float64 seconds, ``i / fps``.
        name: ``"synth-<preset>-seed<seed>"`` (route ``mixed``), else ``"synth-<preset>-<route>-seed<seed>"``.
        route: the route name (see :mod:`gpa_adapt.synth.routes`).
    """

    images: Tensor
    depth: Tensor
    dynamic_mask: Tensor
    poses: Tensor
    K: Tensor
    timestamps: Tensor
    name: str
    preset: str = "clear"
    seed: int = 0
    knobs: Any = field(default=None, repr=False)
    route: str = "mixed"

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def frame(self, index: int) -> Tensor:
        """Frame ``index`` as a ``(3, H, W)`` float32 tensor in [0, 1] (negative indices from the end)."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame index {index} out of range for {self.name} with {len(self)} frames")
        return self.images[index]

    def gt_depth(self, index: int) -> Tensor:
        """Exact rendered z-depth ``(H, W)`` float32 of frame ``index`` (0 on sky: no surface)."""
        return self.depth[index]

    @property
    def gt_poses(self) -> Tensor:
        """Ground-truth camera-to-world poses ``(N, 4, 4)`` float64 (same as :attr:`poses`)."""
        return self.poses

    @property
    def size(self) -> tuple[int, int]:
        """``(H, W)`` of the frames."""
        return int(self.images.shape[-2]), int(self.images.shape[-1])

    def to_numpy(self) -> dict[str, Any]:
        """All arrays as numpy (images ``(N, H, W, 3)``), for OpenCV-based tools."""
        return {
            "images": self.images.permute(0, 2, 3, 1).numpy(),
            "depth": self.depth.numpy(),
            "dynamic_mask": self.dynamic_mask.numpy(),
            "poses": self.poses.numpy(),
            "K": self.K.to(torch.float64).numpy(),
            "timestamps": self.timestamps.numpy(),
        }
