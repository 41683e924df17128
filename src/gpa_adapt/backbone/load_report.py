"""What :func:`gpa_adapt.backbone.load_backbone` did with each checkpoint tensor (one record per load)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["LoadReport"]


@dataclass(frozen=True)
class LoadReport:
    """What :func:`load_backbone` did with each checkpoint tensor.

    ``skipped``: keys of heads that were switched off (deliberate, never an error);
    ``missing`` / ``unexpected``: key differences tolerated with ``strict=False``;
    ``ignored``: tensors outside the model prefix (e.g. optimizer state, reference vectors);
    ``absent_heads``: requested heads that the config or module does not have;
    ``assumed``: config fields that shapes cannot show, taken from a convention (dotted path -> value).
    """

    source: str
    config_source: str
    heads: tuple[str, ...]
    prefix: str = ""
    loaded: int = 0
    skipped: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()
    unexpected: tuple[str, ...] = ()
    ignored: tuple[str, ...] = ()
    absent_heads: tuple[str, ...] = ()
    assumed: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> str:
        """One line for logs."""
        parts = [
            f"loaded {self.loaded} tensors from {self.source} (heads: {', '.join(self.heads) or 'none'})"
        ]
        if self.prefix:
            parts.append(f"prefix {self.prefix!r} stripped")
        for name in ("skipped", "missing", "unexpected", "ignored"):
            keys = getattr(self, name)
            if keys:
                parts.append(f"{len(keys)} {name}")
        if self.absent_heads:
            parts.append(f"absent heads: {', '.join(self.absent_heads)}")
        return "; ".join(parts)
