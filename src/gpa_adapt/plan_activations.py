"""Bytes a block and a DPT head keep for backward: the activation tables of :mod:`gpa_adapt.plan`.

Counted per tensor autograd saves (see each function); checked against measured CPU peaks through
:func:`gpa_adapt.plan.plan_memory` in ``tests/test_plan.py``.
"""

from __future__ import annotations

import math

from gpa_adapt.backbone.config import DPTHeadConfig

__all__ = ["block_activation_bytes", "dpt_activation_bytes", "loss_activation_bytes"]

_FP32 = 4
# Full-resolution fp32 maps the GPA objective keeps for backward, per frame (image statistics of
# the SSIM, confidence, smoothness), per pair (the warp: sampling grid, projected depth, warped
# image, masks, SSIM and photometric maps, geometric difference) and per cell of the (target,
# source) grouping the min-aggregation reduces over. Fitted to the measured CPU peak of the loss
# alone (the end of its forward is its high-water mark) with the default terms at 154x518 over
# S = 2..12 and 1..4 anchors: within 3.5 % of each. At small images short windows hold more per
# pixel (up to 1.6x at 84x224 with S = 3: a part that does not scale with the image).
# ``tests/test_plan.py`` checks a window outside the fit.
_LOSS_MAPS_PER_FRAME = 25.6
_LOSS_MAPS_PER_PAIR = 34.3
_LOSS_MAPS_PER_GROUP_CELL = 2.2


def block_activation_bytes(
    tokens: int,
    dim: int,
    hidden: int,
    heads: int,
    *,
    qk_norm: bool,
    rope: bool,
    trainable: bool,
    mixed: bool,
) -> int:
    """Bytes one pre-norm attention block keeps for backward on ``tokens`` tokens (all groups together).

    Input-gradient path (kept whenever gradients flow through the block): LN1 input ``x`` (residual
    dtype), the qkv output ``3 dim`` (v and the QK-norm inputs are views of it), fp32 QK-norm inputs
    under autocast, rotated/normalised q and k for SDPA, SDPA output and logsumexp, LN2 input, fc1
    output (GELU input, ``hidden``). Trainable blocks add the inputs of qkv, proj, fc1, fc2 and of both
    LayerScales (proj and fc2 outputs).
    """
    low = 2 if mixed else _FP32
    per_token = _FP32 * dim  # LN1 input (residual stream is fp32)
    per_token += low * 3 * dim  # qkv output
    if qk_norm and mixed:
        per_token += _FP32 * 2 * dim  # fp32 casts of q, k for the QK LayerNorms
    if qk_norm or rope:
        per_token += low * 2 * dim  # new q, k fed to SDPA
    per_token += low * dim + _FP32 * heads  # SDPA output + logsumexp
    per_token += _FP32 * dim  # LN2 input
    per_token += low * hidden  # fc1 output (GELU input)
    if trainable:
        per_token += low * dim  # LN1 output (qkv input)
        per_token += low * dim  # head-merged attention output (proj input)
        per_token += low * dim  # proj output (LayerScale 1 input)
        per_token += low * dim  # LN2 output (fc1 input)
        per_token += low * hidden  # GELU output (fc2 input)
        per_token += low * dim  # fc2 output (LayerScale 2 input)
    return tokens * per_token


def dpt_activation_bytes(
    cfg: DPTHeadConfig, images: int, grid_hw: tuple[int, int], image_hw: tuple[int, int], trainable: bool
) -> int:
    """Bytes a DPT head keeps for backward over ``images`` frames (it always runs in fp32).

    Counts, per frame, the feature maps of the four taps, the RefineNet residual units (two ReLU
    outputs each), the 1x1 ``out_conv`` inputs after each upsampling, the full-resolution head and
    its outputs. Inputs needed only for weight gradients (conv inputs) count when ``trainable``.
    Adds the backward working set at full resolution (gradient of the 32-channel ReLU and of its
    input, alive together while the saved maps still are), which the measured peaks show.
    """
    grid_h, grid_w = grid_hw
    n = grid_h * grid_w
    coarse = math.ceil(grid_h / 2) * math.ceil(grid_w / 2)
    oc, feats = cfg.out_channels, cfg.features
    scale = 1 / cfg.down_ratio
    full = round(image_hw[0] * scale) * round(image_hw[1] * scale)
    always = 0.0
    weights = 4 * n * cfg.dim_in  # normalised taps laid out as maps (projects input)
    weights += n * sum(oc)  # projects output (+pos embed): resize / layer3_rn input
    weights += 16 * n * oc[0] + 4 * n * oc[1] + coarse * oc[3]  # resize outputs: layer_rn inputs
    always += feats * (2 * coarse + 4 * n + 4 * 4 * n + 4 * 16 * n)  # residual conv units
    weights += feats * (n + 4 * n + 16 * n + 64 * n)  # out_conv inputs after each upsampling
    weights += feats * 64 * n  # output_conv1 input
    if not cfg.feature_only:
        weights += feats // 2 * full  # output_conv2[0] input
        always += 32 * full  # ReLU output (also the last conv's input)
        always += 2 * cfg.output_dim * full  # activations and returned value / confidence
        always += 2 * 32 * full  # backward working set at full resolution
    else:
        always += feats * full
    per_frame = always + (weights if trainable else 0)
    return int(_FP32 * per_frame * images)


def loss_activation_bytes(
    frames: int, pairs: int, group_cells: int, image_hw: tuple[int, int], batch_size: int = 1
) -> int:
    """Bytes the GPA loss holds at the end of its forward for ``batch_size`` windows of ``frames``.

    ``pairs`` is the number of (target, source) pairs of a window and ``group_cells`` the size of
    its per-target grouping (targets x the most sources of one target), as
    :class:`gpa_adapt.losses.sampling.PairSet` has them. Calibrated on the paper's default terms
    (see the constants above); other terms or a custom objective change it.
    """
    maps = (
        _LOSS_MAPS_PER_FRAME * frames + _LOSS_MAPS_PER_PAIR * pairs + _LOSS_MAPS_PER_GROUP_CELL * group_cells
    )
    return int(_FP32 * image_hw[0] * image_hw[1] * maps * batch_size)
