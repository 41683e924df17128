"""Self-supervised losses of GPA-VGGT, composed from named, registered terms.

``GPALoss()`` is the paper's full objective; ``GPALoss.from_config(cfg)`` builds variants (the
ablations of the paper are recipe files that change a few keys). Every component is a registered
term; ``list_loss_terms()`` lists them.

Term contract
-------------
A term is a class (instantiated with its config options) or a function ``fn(ctx, **options)``,
registered with ``@register_loss_term(name, kind=...)``. It receives a
:class:`~gpa_adapt.losses.context.LossContext` ``ctx`` holding the shared tensors — ``ctx.batch``
(images, depth, poses, intrinsics, conf, ...), ``ctx.pairs`` (target / source indices and per-target
grouping), ``ctx.warped`` ``(B, P, 3, H, W)``, ``ctx.valid`` ``(B, P, H, W)``,
``ctx.target_images``, ``ctx.source_images``, ``ctx.photo_error``, ``ctx.identity_error``,
``ctx.geo_diff``, ``ctx.warp.computed_depth`` / ``sampled_depth``, ``ctx.time_gap`` ``(P,)`` and,
for confidence and scalar terms, ``ctx.target_valid`` (the valid set V) — and returns by kind:

==============  ==========================  ===============================================
kind            returns                     used as
==============  ==========================  ===============================================
``pixel``       ``(B, P, H, W)``            ``weight · map`` added to the per-source cost C_s
``weight``      ``(P,)`` or ``(B, P, H, W)``  multiplies C_s (e.g. temporal decay)
``mask``        ``(B, T, H, W)`` bool        intersected into the valid set V (auto-mask)
``confidence``  ``(B, T, H, W)`` or None    multiplies the selected cost; adds ``weight · E_V[-log C]``
``scalar``      0-dim tensor or None        ``weight · value`` added to the total
``aggregation`` called ``agg(cost, valid)``  reduces ``(B, T, M, H, W)`` over sources (min / mean / softmin)
==============  ==========================  ===============================================

None means "input absent": the term contributes 0 and ``parts[name + '_active']`` is 0. A term may
also declare, as attributes: ``requires`` (optional batch inputs it needs, e.g. ``("poses_reverse",)``:
the trainer then computes them), ``context`` (settings of the shared context it defines, e.g. the
``photo`` term's ``{"ssim_weight": 0.85}`` that the auto-mask reads too) and, for confidence terms,
``regulariser(C, valid)`` (a scalar added with the term's weight, ``E_V[-log C]`` for ``conf``).
``GPALoss`` knows no term by name. A custom term is a few lines::

    from gpa_adapt.losses import GPALoss, register_loss_term

    @register_loss_term("warp_l2", kind="pixel")
    def warp_l2(ctx, scale: float = 1.0):
        return scale * ((ctx.warped - ctx.target_images) ** 2).mean(dim=2)

    loss = GPALoss.from_config({"terms": {"warp_l2": {"weight": 0.5, "scale": 2.0}}})

Third-party packages can ship terms through the entry-point group ``gpa_adapt.loss_terms``
(see :mod:`gpa_adapt.losses.registry`).
"""

from __future__ import annotations

from gpa_adapt.losses import (  # noqa: F401 - importing registers the built-in terms
    aggregation,
    automask,
    confidence,
    decay,
    geometric,
    intrinsics_prior,
    photo,
    pose,
    smoothness,
)
from gpa_adapt.losses.composite import GPALoss, LossOutput
from gpa_adapt.losses.context import Aggregated, LossBatch, LossContext, as_loss_batch
from gpa_adapt.losses.loss_config import default_loss_config
from gpa_adapt.losses.photometric import photometric_error, ssim_dissimilarity
from gpa_adapt.losses.pose import reverse_window_poses, se3_distance
from gpa_adapt.losses.registry import (
    ENTRY_POINT_GROUP,
    TERM_KINDS,
    build_loss_term,
    clear_plugin_cache,
    get_loss_term,
    list_loss_terms,
    register_loss_term,
)
from gpa_adapt.losses.smoothness import edge_aware_smoothness

__all__ = [
    "ENTRY_POINT_GROUP",
    "TERM_KINDS",
    "Aggregated",
    "GPALoss",
    "LossBatch",
    "LossContext",
    "LossOutput",
    "as_loss_batch",
    "build_loss_term",
    "clear_plugin_cache",
    "default_loss_config",
    "edge_aware_smoothness",
    "get_loss_term",
    "list_loss_terms",
    "photometric_error",
    "register_loss_term",
    "reverse_window_poses",
    "se3_distance",
    "ssim_dissimilarity",
]
