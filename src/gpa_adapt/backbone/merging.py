"""Training-free token merging in the aggregator's global-attention blocks (FastVGGT-style).

Global attention over ``S`` frames costs ``O((S*P)^2)``; many patch tokens of neighbouring frames
are near-duplicates. Before attention, :class:`TokenMergingAttention` averages the q, k, v of each
"src" token into its most similar "dst" token, runs SDPA on the reduced set, and copies each dst
output back to the src positions it absorbed, so the block still sees ``N = S*P`` tokens.

Token roles (per sequence, frame-major layout ``t = frame * P + local``):

* protected (never merged, never a merge target): all tokens of frame 0, the ``patch_start_idx``
  camera/register tokens of every frame, and every ``protect_stride``-th token (a uniform subset, as
  in FastVGGT's "protection");
* dst: the top-left patch of every 2x2 cell of the patch grid in frames 1..S-1 (deterministic);
* src: the remaining patch tokens. Each src links to its most similar dst (cosine similarity of the
  **keys as attention sees them** -- after QK-norm and RoPE -- averaged over heads, computed as one
  matmul of per-head-normalised keys); the ``r = min(int(ratio * N), #src)`` best-linked src merge.

With ``proportional=True`` (default) a merged token of size ``m`` gets ``log m`` added to its
attention logits, so a group of identical tokens attends and is attended exactly like the
originals (ToMe's proportional attention; FastVGGT omits it). ``ratio=0`` is the exact baseline.

Use::

    with enable_token_merging(model, ratio=0.5):
        predictions = model(images)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gpa_adapt.backbone.layers import sdpa_attention
from gpa_adapt.errors import ConfigError

__all__ = [
    "TokenMerging",
    "TokenMergingAttention",
    "disable_token_merging",
    "enable_token_merging",
    "expected_attended_tokens",
    "merge_partition",
]

_SIMILARITY_CHUNK_ELEMENTS = 1 << 24


def merge_partition(
    frames: int,
    grid_hw: tuple[int, int],
    num_special: int,
    *,
    protect_first_frame: bool = True,
    protect_special: bool = True,
    protect_stride: int = 10,
    device: torch.device | None = None,
) -> tuple[Tensor, Tensor]:
    """Token indices ``(src, dst)`` (1-D, ascending) of one ``frames x (num_special + h*w)`` sequence.

    Tokens in neither set are protected. See the module docstring for the rules; with
    ``protect_special=False`` the special tokens of frames 1..S-1 become src candidates.
    """
    grid_h, grid_w = grid_hw
    per_frame = num_special + grid_h * grid_w
    t = torch.arange(frames * per_frame, device=device)
    frame, local = t // per_frame, t % per_frame
    patch = (local - num_special).clamp(min=0)
    is_patch = local >= num_special
    protected = torch.zeros_like(t, dtype=torch.bool)
    if protect_first_frame:
        protected |= frame == 0
    if protect_special:
        protected |= ~is_patch
    if protect_stride > 0:
        protected |= t % protect_stride == 0
    corner = is_patch & (patch // grid_w % 2 == 0) & (patch % grid_w % 2 == 0)
    dst = corner & ~protected
    src = ~corner & ~protected
    return src.nonzero().squeeze(1), dst.nonzero().squeeze(1)


class TokenMergingAttention:
    """Drop-in ``attention_fn(q, k, v)`` for global blocks, ``(B, heads, N, d) -> (B, heads, N, d)``.

    ``grid_hw`` (the patch grid of the current images) must be set before each call; the
    aggregator pre-hook installed by :func:`enable_token_merging` does it. After a call,
    ``last_tokens`` and ``last_attended`` hold ``N`` and the reduced token count.
    """

    def __init__(
        self,
        ratio: float,
        num_special: int,
        *,
        protect_first_frame: bool = True,
        protect_special: bool = True,
        protect_stride: int = 10,
        proportional: bool = True,
    ) -> None:
        if not 0.0 <= ratio < 1.0:
            raise ConfigError(f"token merging ratio must be in [0, 1), got {ratio}")
        if protect_stride < 0:
            raise ConfigError(f"token merging protect_stride must be >= 0, got {protect_stride}")
        self.ratio = float(ratio)
        self.num_special = int(num_special)
        self.protect_first_frame = protect_first_frame
        self.protect_special = protect_special
        self.protect_stride = int(protect_stride)
        self.proportional = proportional
        self.grid_hw: tuple[int, int] | None = None
        self.last_tokens = 0
        self.last_attended = 0
        self._partitions: dict[tuple, tuple[Tensor, Tensor]] = {}

    @property
    def tokens_per_frame(self) -> int:
        """``P = num_special + h*w`` for the current ``grid_hw``."""
        if self.grid_hw is None:
            raise RuntimeError(
                "token merging needs the patch grid: set .grid_hw or run it through the aggregator "
                "(enable_token_merging installs a pre-hook that sets it)"
            )
        return self.num_special + self.grid_hw[0] * self.grid_hw[1]

    def __call__(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        tokens = q.shape[2]
        per_frame = self.tokens_per_frame
        if tokens % per_frame:
            raise ValueError(f"token merging: {tokens} tokens is not a multiple of P={per_frame} per frame")
        self.last_tokens = self.last_attended = tokens
        key = (tokens // per_frame, self.grid_hw, q.device)
        if key not in self._partitions:  # same for every global block of a forward
            self._partitions = {
                key: merge_partition(
                    tokens // per_frame,
                    self.grid_hw,
                    self.num_special,
                    protect_first_frame=self.protect_first_frame,
                    protect_special=self.protect_special,
                    protect_stride=self.protect_stride,
                    device=q.device,
                )
            }
        src, dst = self._partitions[key]
        num_merged = min(int(self.ratio * tokens), src.numel())
        if num_merged == 0 or dst.numel() == 0:
            return sdpa_attention(q, k, v)
        plan = _merge_plan(k, src, dst, num_merged)
        self.last_attended = tokens - num_merged
        return _merged_attention(q, k, v, plan, self.proportional)


@dataclass
class _MergePlan:
    """Flat (batch-major) indices describing one merge: ``B*N`` tokens -> ``B*M`` tokens."""

    src: Tensor  # (B*r,) merged src tokens
    dst: Tensor  # (B*r,) their dst tokens
    kept: Tensor  # (B*M,) tokens that stay, ascending
    representative: Tensor  # (B*N,) row of the reduced set that carries each token's output
    sizes: Tensor  # (B*M,) tokens represented by each kept token


def _merge_plan(k: Tensor, src: Tensor, dst: Tensor, num_merged: int) -> _MergePlan:
    batch, heads, tokens, dim = k.shape
    keys = F.normalize(k.detach(), dim=-1).permute(0, 2, 1, 3).reshape(batch, tokens, heads * dim)
    dst_keys = keys[:, dst].transpose(1, 2)
    chunk = max(1, _SIMILARITY_CHUNK_ELEMENTS // max(1, batch * dst.numel()))
    scores, links = [], []
    for start in range(0, src.numel(), chunk):
        similarity = keys[:, src[start : start + chunk]] @ dst_keys
        best = similarity.max(dim=-1)
        scores.append(best.values)
        links.append(best.indices)
    score, link = torch.cat(scores, dim=1), torch.cat(links, dim=1)
    chosen = score.topk(num_merged, dim=1).indices
    offset = (torch.arange(batch, device=k.device) * tokens)[:, None]
    src_flat = (src[chosen] + offset).reshape(-1)
    dst_flat = (dst[link.gather(1, chosen)] + offset).reshape(-1)
    merged = torch.zeros(batch * tokens, dtype=torch.bool, device=k.device)
    merged[src_flat] = True
    kept = (~merged).nonzero().squeeze(1)
    row = torch.cumsum(~merged, dim=0) - 1
    carrier = torch.arange(batch * tokens, device=k.device)
    carrier[src_flat] = dst_flat
    sizes = torch.ones(batch * tokens, device=k.device).index_add_(
        0, dst_flat, torch.ones(dst_flat.numel(), device=k.device)
    )
    return _MergePlan(src_flat, dst_flat, kept, row[carrier], sizes[kept])


def _merged_attention(q: Tensor, k: Tensor, v: Tensor, plan: _MergePlan, proportional: bool) -> Tensor:
    batch, heads, tokens, dim = q.shape
    flat = torch.stack((q, k, v), dim=2).permute(0, 3, 2, 1, 4).reshape(batch * tokens, 3 * heads * dim)
    summed = flat.index_add(0, plan.dst, flat[plan.src])
    reduced = summed[plan.kept] / plan.sizes[:, None].to(flat.dtype)
    reduced = reduced.reshape(batch, -1, 3, heads, dim).permute(2, 0, 3, 1, 4)
    mask = None
    if proportional:
        mask = plan.sizes.log().to(q.dtype).reshape(batch, 1, 1, -1)
    out = F.scaled_dot_product_attention(reduced[0], reduced[1], reduced[2], attn_mask=mask)
    out = out.permute(0, 2, 1, 3).reshape(-1, heads * dim)[plan.representative]
    return out.reshape(batch, tokens, heads, dim).permute(0, 2, 1, 3)


@dataclass
class TokenMerging:
    """Handle returned by :func:`enable_token_merging`; ``remove()`` (or leaving ``with``) undoes it."""

    aggregator: nn.Module
    attention: TokenMergingAttention
    blocks: list[nn.Module] = field(default_factory=list)
    _previous: list = field(default_factory=list)
    _hook: object | None = None

    @property
    def attended_fraction(self) -> float:
        """Reduced / full token count of the last merged call (1.0 before any call)."""
        return self.attention.last_attended / max(1, self.attention.last_tokens)

    def remove(self) -> None:
        """Restore the previous ``attention_fn`` of every patched block and drop the grid hook."""
        for block, previous in zip(self.blocks, self._previous, strict=True):
            block.attn.attention_fn = previous
        if self._hook is not None:
            self._hook.remove()
        self.blocks, self._previous, self._hook = [], [], None
        if getattr(self.aggregator, "_token_merging", None) is self:
            del self.aggregator._token_merging

    def __enter__(self) -> TokenMerging:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()


def _find_aggregator(model_or_aggregator: nn.Module) -> nn.Module:
    module = getattr(model_or_aggregator, "aggregator", model_or_aggregator)
    if not hasattr(module, "global_blocks") or not hasattr(module, "patch_start_idx"):
        raise ConfigError(
            "enable_token_merging expects a VGGT model or its Aggregator, "
            f"got {type(model_or_aggregator).__name__}"
        )
    return module


def enable_token_merging(
    model_or_aggregator: nn.Module,
    ratio: float = 0.5,
    *,
    protect_first_frame: bool = True,
    protect_special: bool = True,
    protect_stride: int = 10,
    proportional: bool = True,
    start_block: int = 0,
) -> TokenMerging:
    """Merge tokens in global blocks ``start_block..depth-1`` (inference option, no training needed).

    Replaces those blocks' ``attn.attention_fn`` with one shared :class:`TokenMergingAttention`
    and registers a forward pre-hook on the aggregator that records the patch grid of each input
    ``(B, S, 3, H, W)``. Returns a :class:`TokenMerging` handle (also a context manager).
    Enabling again first removes the previous merging.
    """
    aggregator = _find_aggregator(model_or_aggregator)
    disable_token_merging(aggregator)
    depth = len(aggregator.global_blocks)
    if not 0 <= start_block <= depth:
        raise ConfigError(f"token merging start_block must be in [0, {depth}], got {start_block}")
    attention = TokenMergingAttention(
        ratio,
        aggregator.patch_start_idx,
        protect_first_frame=protect_first_frame,
        protect_special=protect_special,
        protect_stride=protect_stride,
        proportional=proportional,
    )
    patch = aggregator.cfg.patch_size

    def record_grid(_module: nn.Module, args: tuple, kwargs: dict) -> None:
        images = args[0] if args else kwargs["images"]
        attention.grid_hw = (images.shape[-2] // patch, images.shape[-1] // patch)

    handle = TokenMerging(aggregator, attention)
    for block in aggregator.global_blocks[start_block:]:
        handle.blocks.append(block)
        handle._previous.append(block.attn.attention_fn)
        block.attn.attention_fn = attention
    handle._hook = aggregator.register_forward_pre_hook(record_grid, with_kwargs=True)
    aggregator._token_merging = handle
    return handle


def disable_token_merging(model_or_aggregator: nn.Module) -> bool:
    """Undo :func:`enable_token_merging`; returns whether merging was on."""
    aggregator = _find_aggregator(model_or_aggregator)
    handle = getattr(aggregator, "_token_merging", None)
    if handle is None:
        return False
    handle.remove()
    return True


def expected_attended_tokens(
    frames: int, grid_hw: tuple[int, int], num_special: int, ratio: float, **kw
) -> int:
    """Tokens one merged global block attends over (for planning and tests): ``N - r``."""
    src, dst = merge_partition(frames, grid_hw, num_special, **kw)
    tokens = frames * (num_special + grid_hw[0] * grid_hw[1])
    merged = min(int(ratio * tokens), src.numel()) if dst.numel() else 0
    return tokens - merged
