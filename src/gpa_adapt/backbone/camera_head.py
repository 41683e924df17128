"""Iterative camera head: refines a 9-number pose encoding per frame with an AdaLN-modulated trunk."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpa_adapt.backbone.config import CameraHeadConfig
from gpa_adapt.backbone.dpt import require_layer
from gpa_adapt.backbone.layers import Block, Mlp
from gpa_adapt.errors import ConfigError

__all__ = ["POSE_ENCODING_DIMS", "CameraHead"]

POSE_ENCODING_DIMS = {"absT_quaR_FoV": 9}
_ACTIVATIONS = ("linear", "relu", "exp", "inv_log")


def _activate(x: Tensor, name: str) -> Tensor:
    if name == "linear":
        return x
    if name == "relu":
        return F.relu(x)
    if name == "exp":
        return torch.exp(x)
    return torch.sign(x) * (torch.exp(torch.abs(x)) - 1.0)


class CameraHead(nn.Module):
    """``forward(aggregated_tokens_list, num_iterations=None) -> list of (B, S, 9)`` activated encodings.

    Reads the camera token (index 0) of the last aggregator output; each iteration adds a delta
    to the running (pre-activation) encoding.
    """

    def __init__(self, cfg: CameraHeadConfig) -> None:
        super().__init__()
        if cfg.pose_encoding_type not in POSE_ENCODING_DIMS:
            raise ConfigError(
                f"camera_head.pose_encoding_type {cfg.pose_encoding_type!r} is not supported; "
                f"expected one of {sorted(POSE_ENCODING_DIMS)}"
            )
        for key in ("trans_act", "quat_act", "fl_act"):
            if getattr(cfg, key) not in _ACTIVATIONS:
                raise ConfigError(
                    f"camera_head.{key} {getattr(cfg, key)!r} unknown; expected one of {_ACTIVATIONS}"
                )
        self.cfg = cfg
        dim = cfg.dim_in
        self.target_dim = POSE_ENCODING_DIMS[cfg.pose_encoding_type]
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, self.target_dim))
        self.trunk = nn.Sequential(
            *[
                Block(dim, cfg.num_heads, mlp_ratio=cfg.mlp_ratio, init_values=cfg.init_values, norm_eps=1e-5)
                for _ in range(cfg.trunk_depth)
            ]
        )
        self.token_norm = nn.LayerNorm(dim, eps=1e-5)
        self.trunk_norm = nn.LayerNorm(dim, eps=1e-5)
        self.embed_pose = nn.Linear(self.target_dim, dim)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        self.adaln_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim, dim // 2, out_dim=self.target_dim)

    def activate(self, encoding: Tensor) -> Tensor:
        """Apply translation / quaternion / field-of-view activations to ``(..., 9)``."""
        cfg = self.cfg
        return torch.cat(
            [
                _activate(encoding[..., :3], cfg.trans_act),
                _activate(encoding[..., 3:7], cfg.quat_act),
                _activate(encoding[..., 7:], cfg.fl_act),
            ],
            dim=-1,
        )

    def forward(
        self, aggregated_tokens_list: Sequence[Tensor | None], num_iterations: int | None = None
    ) -> list[Tensor]:
        iterations = self.cfg.num_iterations if num_iterations is None else num_iterations
        tokens = self.token_norm(require_layer(aggregated_tokens_list, -1, "camera head")[:, :, 0])
        batch, frames = tokens.shape[:2]
        normed = self.adaln_norm(tokens)
        encoding: Tensor | None = None
        outputs = []
        for _ in range(iterations):
            if encoding is None:
                cond = self.embed_pose(self.empty_pose_tokens.expand(batch, frames, -1))
            else:
                cond = self.embed_pose(encoding.detach())
            shift, scale, gate = self.poseLN_modulation(cond).chunk(3, dim=-1)
            z = gate * (normed * (1 + scale) + shift) + tokens
            z = self.trunk(z)
            delta = self.pose_branch(self.trunk_norm(z))
            encoding = delta if encoding is None else encoding + delta
            outputs.append(self.activate(encoding))
        return outputs
