"""Seeded synthetic driving sequences with exact ground truth (depth, poses, dynamic masks).

``render_sequence(preset="clear", frames=40, size=(128, 416), seed=0, route="mixed", **knobs)``
ray-casts a procedural street (road with lane markings and kerbs, facades, crates, poles, trees,
parked and moving cars, pedestrians, sky) seen from a camera 1.65 m above the road on a car that
drives, turns and stops. ``route`` picks the road's shape (:data:`ROUTES`: ``mixed``, ``straight``,
``curves``, ``junctions``, ``hills``, ``loop``; see :mod:`gpa_adapt.synth.routes`), the knobs
(:class:`SynthKnobs`) everything else, including the intrinsics (``focal_scale``, ``principal_dx``,
``principal_dy``) and look-alike textures (``repeat_textures``). ``write_kitti`` / ``read_kitti``
store and load a sequence in the KITTI-odometry layout; ``rotated_views`` shows rendered frames through
cameras turned about their centres (exact images, depth and poses), for rotation-jitter pre-training.
"""

from __future__ import annotations

from gpa_adapt.synth.kitti_io import read_kitti, write_kitti
from gpa_adapt.synth.presets import PRESETS, SynthKnobs, list_presets
from gpa_adapt.synth.render import KITTI_K, KITTI_SIZE, intrinsics_for, render_sequence
from gpa_adapt.synth.rotated_views import rotated_views
from gpa_adapt.synth.routes import ROUTES
from gpa_adapt.synth.sequence import SynthSequence

__all__ = [
    "KITTI_K",
    "KITTI_SIZE",
    "PRESETS",
    "ROUTES",
    "SynthKnobs",
    "SynthSequence",
    "intrinsics_for",
    "list_presets",
    "read_kitti",
    "render_sequence",
    "rotated_views",
    "write_kitti",
]
