"""VGGT-compatible network (aggregator, camera/depth/point/track heads) and its checkpoint loading."""

from __future__ import annotations

from typing import Any

from gpa_adapt.backbone.config import VGGTConfig
from gpa_adapt.backbone.pose_encoding import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri
from gpa_adapt.backbone.vggt import VGGT, build_vggt

__all__ = [
    "VGGT",
    "CheckpointError",
    "VGGTConfig",
    "build_vggt",
    "empty_vggt",
    "extri_intri_to_pose_encoding",
    "load_backbone",
    "pose_encoding_to_extri_intri",
    "read_checkpoint_config",
    "save_backbone",
    "without_heads",
]

_LAZY = {
    "empty_vggt": "gpa_adapt.backbone.loading",
    "load_backbone": "gpa_adapt.backbone.loading",
    "read_checkpoint_config": "gpa_adapt.backbone.checkpoint_layout",
    "save_backbone": "gpa_adapt.backbone.checkpoint_layout",
    "without_heads": "gpa_adapt.backbone.module_source",
    "CheckpointError": "gpa_adapt.errors",
}


def __getattr__(name: str) -> Any:
    """Import the checkpoint loader only when it is first used."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'gpa_adapt.backbone' has no attribute {name!r}")
