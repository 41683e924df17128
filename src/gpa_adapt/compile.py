"""Optional ``torch.compile`` of the backbone's transformer blocks (same outputs, faster kernels).

Compiling block by block (rather than the whole model) keeps graphs small, reuses one compiled
graph for all blocks of the same shape, and leaves the Python control flow of the aggregator
(alternation, checkpointing, token-merging hooks) in eager mode.
"""

from __future__ import annotations

from torch import nn

__all__ = ["compile_backbone", "compiled_blocks"]


def compiled_blocks(model: nn.Module, include_embedder: bool = True) -> list[nn.Module]:
    """The blocks :func:`compile_backbone` compiles: aggregator frame/global (and DINOv2) blocks."""
    aggregator = getattr(model, "aggregator", model)
    blocks = [*aggregator.frame_blocks, *aggregator.global_blocks]
    if include_embedder:
        blocks += list(aggregator.patch_embed.blocks)
    return blocks


def compile_backbone(
    model: nn.Module,
    mode: str | None = None,
    *,
    backend: str = "inductor",
    dynamic: bool | None = None,
    include_embedder: bool = True,
) -> nn.Module:
    """Compile every transformer block of a VGGT model (or aggregator) in place and return the model.

    ``mode`` is passed to ``torch.compile`` (``None``, ``"reduce-overhead"``, ``"max-autotune"``).
    Swapped ``attention_fn`` hooks (token merging) keep working: they are traced on the next call.
    The first forward pays the compile time; outputs match eager within float rounding.
    """
    for block in compiled_blocks(model, include_embedder):
        block.compile(mode=mode, backend=backend, dynamic=dynamic)
    return model
