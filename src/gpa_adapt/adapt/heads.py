"""GPA camera and depth branches: how VGGT-typed head outputs are read as GPA predictions.

The heads themselves stay VGGT's :class:`~gpa_adapt.backbone.camera_head.CameraHead` and
:class:`~gpa_adapt.backbone.dpt.DPTHead` (same module types, same state-dict keys, default
activations), so an exported checkpoint loads into VGGT-style loaders. Only the reading differs.

Camera branch, from the last activated 9-number encoding ``e (B, S, 9)`` of the camera head:

* ``e[..., 0:3]`` / ``e[..., 3:7]`` (translation, ``xyzw`` quaternion of a world-to-camera transform
  ``E_i``, as in VGGT) give camera-to-world poses that are re-anchored exactly on frame 0:
  ``P_i = E_0 @ inv(E_i)`` so ``P_0 = I`` whatever the head says for frame 0.
* Because frame 0 is the reference by construction, its translation slots ``e[:, 0, 0:2]`` are free;
  GPA reads them as the principal-point offset of the window's shared K:
  ``c = c_data + principal_range * (W, H) * tanh(e[:, 0, 0:2])``.
* ``e[..., 7:9]`` (``fov_h``, ``fov_w``, radians) give focal lengths with VGGT's formula
  ``f = (size/2)/tan(fov/2)``; the scene-level focal is the per-window mean of
  ``log(f / f_data)``, squashed into ``f_data * exp(±log(1 + focal_range))`` with a tanh.

Depth branch, from the depth head's ``exp``-activated first channel ``d = e^v`` and its
confidence ``C = 1 + e^c``: the Monodepth2 normalised inverse depth is
``sigma = sigmoid(-v) = 1/(1+d)``, ``disp = 1/max_depth + (1/min_depth - 1/max_depth) * sigma`` and
metric ``depth = 1/disp``. The sign keeps VGGT's ordering (a larger ``d`` is a farther pixel), so a
pretrained depth head (``backbone.init: full``) starts from a monotone warp of its own depth.

With ``heads.depth_reading: vggt`` the depth branch reads the head as VGGT does instead,
``depth = clamp(d, min_depth, max_depth)``: the Monodepth2 warp above compresses a pretrained head's
depth range (normalised depths 0.3..3 come out as 0.65..1.96), so the view synthesis of a pretrained
network (``backbone.init: full``) would start from distorted geometry; :func:`vggt_depth`.

A fresh camera head (:func:`init_fresh_camera_head`) starts at identity motion: the last layer of
its pose MLP is zero and its bias is ``(0, 0, 0, 0, 0, 0, 1/n, fov_h/n, fov_w/n)`` for ``n``
refinement iterations (the head sums one delta per iteration), i.e. identity rotation, zero
translation, zero principal-point offset and the configured field of view.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gpa_adapt.backbone.pose_encoding import pose_encoding_to_extri_intri
from gpa_adapt.errors import ConfigError
from gpa_adapt.geometry import make_se3, quaternion_to_matrix, w2c_to_window_poses
from gpa_adapt.recipe import HeadsSection

__all__ = [
    "DEPTH_READINGS",
    "BranchOutput",
    "gpa_camera",
    "gpa_depth",
    "init_fresh_camera_head",
    "read_heads",
    "vggt_camera",
    "vggt_depth",
]


@dataclass
class BranchOutput:
    """Predictions of one window batch.

    ``poses`` ``(B, S, 4, 4)`` camera-to-world relative to frame 0; ``intrinsics`` ``(B, 3, 3)``
    predicted scene K; ``depth`` / ``disp`` / ``conf`` ``(B, S, H, W)``.
    """

    poses: Tensor
    intrinsics: Tensor
    depth: Tensor
    disp: Tensor
    conf: Tensor


def _extrinsics_to_window_poses(translation: Tensor, quat_xyzw: Tensor) -> Tensor:
    """World-to-camera ``t (B, S, 3)``, ``q (B, S, 4)`` -> camera-to-world ``(B, S, 4, 4)``, frame 0 = I."""
    return w2c_to_window_poses(make_se3(quaternion_to_matrix(quat_xyzw, order="xyzw"), translation))


def gpa_camera(
    encoding: Tensor,
    image_hw: tuple[int, int],
    data_intrinsics: Tensor,
    focal_range: float = 0.25,
    principal_range: float = 0.05,
) -> tuple[Tensor, Tensor]:
    """GPA reading of camera-head encodings ``(B, S, 9)``.

    Returns window poses ``(B, S, 4, 4)`` (camera-to-world, ``poses[:, 0] = I``) and one predicted
    K ``(B, 3, 3)`` per window, bounded around ``data_intrinsics`` ``(B, 3, 3)`` (pixels of the
    network input of size ``image_hw``).
    """
    height, width = image_hw
    encoding = encoding.float()
    poses = _extrinsics_to_window_poses(encoding[..., :3], encoding[..., 3:7])

    tiny = 1e-4
    fy_raw = (height / 2.0) / torch.tan(encoding[..., 7].clamp(tiny, math.pi - tiny) / 2.0)
    fx_raw = (width / 2.0) / torch.tan(encoding[..., 8].clamp(tiny, math.pi - tiny) / 2.0)
    f_data = torch.stack([data_intrinsics[:, 0, 0], data_intrinsics[:, 1, 1]], dim=-1).float()
    log_ratio = torch.log(torch.stack([fx_raw, fy_raw], dim=-1) / f_data[:, None]).mean(dim=1)
    bound = math.log1p(focal_range)
    focal = f_data * torch.exp(bound * torch.tanh(log_ratio / bound))

    c_data = torch.stack([data_intrinsics[:, 0, 2], data_intrinsics[:, 1, 2]], dim=-1).float()
    size = torch.tensor([width, height], dtype=focal.dtype, device=focal.device)
    centre = c_data + principal_range * size * torch.tanh(encoding[:, 0, 0:2])

    K = torch.zeros(encoding.shape[0], 3, 3, dtype=focal.dtype, device=focal.device)
    K[:, 0, 0], K[:, 1, 1] = focal[:, 0], focal[:, 1]
    K[:, 0, 2], K[:, 1, 2] = centre[:, 0], centre[:, 1]
    K[:, 2, 2] = 1.0
    return poses, K


def gpa_depth(depth_raw: Tensor, min_depth: float, max_depth: float) -> tuple[Tensor, Tensor]:
    """Depth-head channel ``d = e^v`` ``(B, S, H, W[, 1])`` -> metric ``(depth, disp)`` ``(B, S, H, W)``."""
    if depth_raw.shape[-1] == 1 and depth_raw.dim() == 5:
        depth_raw = depth_raw[..., 0]
    d = depth_raw.float().clamp(max=1e30)
    sigma = 1.0 / (1.0 + d)
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    disp = min_disp + (max_disp - min_disp) * sigma
    return 1.0 / disp, disp


def vggt_depth(depth_raw: Tensor, min_depth: float, max_depth: float) -> tuple[Tensor, Tensor]:
    """Depth-head channel ``d`` ``(B, S, H, W[, 1])`` read as VGGT does, clamped to the range ->
    ``(depth, disp)`` ``(B, S, H, W)``."""
    if depth_raw.shape[-1] == 1 and depth_raw.dim() == 5:
        depth_raw = depth_raw[..., 0]
    depth = depth_raw.float().clamp(min_depth, max_depth)
    return depth, 1.0 / depth


DEPTH_READINGS = {"monodepth2": gpa_depth, "vggt": vggt_depth}
"""``heads.depth_reading`` -> the function reading the depth head's first channel (an unresolved
``auto``, from a section built without :func:`~gpa_adapt.recipe.load_recipe`, reads as monodepth2)."""


def vggt_camera(encoding: Tensor, image_hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """VGGT's own reading: window poses ``(B, S, 4, 4)`` (frame 0 = I) and frame-0 K ``(B, 3, 3)``."""
    extrinsics, intrinsics = pose_encoding_to_extri_intri(encoding.float(), image_hw)
    return w2c_to_window_poses(torch.cat([extrinsics, _bottom_row(extrinsics)], dim=-2)), intrinsics[:, 0]


def _bottom_row(extrinsics: Tensor) -> Tensor:
    row = torch.zeros(*extrinsics.shape[:-2], 1, 4, dtype=extrinsics.dtype, device=extrinsics.device)
    row[..., 0, 3] = 1.0
    return row


def read_heads(
    outputs: Mapping[str, Tensor],
    image_hw: tuple[int, int],
    intrinsics: Tensor | None,
    heads: HeadsSection,
) -> BranchOutput:
    """Read a VGGT forward's ``pose_enc`` / ``depth`` / ``depth_conf`` as GPA or VGGT predictions.

    ``heads.mode == "vggt"``: VGGT's own reading (normalised scale, depth straight from the head, K
    from the predicted fields of view). ``"gpa"``: the GPA branches of this module's docstring around
    the data set's ``intrinsics (B, 3, 3)``; without them, VGGT's predicted K stands in.
    """
    encoding, depth_raw, conf = outputs["pose_enc"], outputs["depth"], outputs["depth_conf"].float()
    if heads.mode == "vggt":
        poses, K = vggt_camera(encoding, image_hw)
        depth = depth_raw[..., 0].float()
        return BranchOutput(poses, K, depth, 1.0 / depth.clamp_min(1e-6), conf)
    if intrinsics is None:
        intrinsics = vggt_camera(encoding.detach(), image_hw)[1]
    poses, K = gpa_camera(encoding, image_hw, intrinsics, heads.focal_range, heads.principal_range)
    reading = DEPTH_READINGS.get("monodepth2" if heads.depth_reading == "auto" else heads.depth_reading)
    if reading is None:
        raise ConfigError(
            f"heads.depth_reading must be one of {sorted(DEPTH_READINGS)}, got {heads.depth_reading!r}"
        )
    depth, disp = reading(depth_raw, heads.min_depth, heads.max_depth)
    return BranchOutput(poses, K, depth, disp, conf)


@torch.no_grad()
def init_fresh_camera_head(head: nn.Module, init_fov_deg: float = 60.0, aspect_hw: float = 1.0) -> None:
    """Make a (freshly drawn) camera head predict identity motion and the given field of view.

    ``aspect_hw`` (image height / width) sets the vertical FoV from the horizontal one for square
    pixels: ``tan(fov_h/2) = aspect_hw * tan(fov_w/2)``.
    """
    last = head.pose_branch.fc2
    iterations = max(int(head.cfg.num_iterations), 1)
    fov_w = math.radians(init_fov_deg)
    fov_h = 2.0 * math.atan(aspect_hw * math.tan(fov_w / 2.0))
    bias = torch.zeros_like(last.bias)
    bias[6] = 1.0
    bias[7] = fov_h
    bias[8] = fov_w
    last.weight.zero_()
    last.bias.copy_(bias / iterations)
