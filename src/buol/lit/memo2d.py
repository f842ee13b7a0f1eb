"""The frozen 2D model's outputs kept per training frame, so later 3D epochs skip its forward.

The 2D model is frozen and in eval mode, and the training frames are not augmented, so a frame's
2D outputs are the same in every epoch: computing them once saves the 2D forward of every later
epoch (the ablation's second 3D epoch in 0.79x the time, docs/benchmarks.md).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor


class Outputs2DMemo:
    """Per-frame 2D outputs up to a memory budget.

    Args:
        max_bytes: the most bytes of outputs kept (frames past it are computed every time);
            0 keeps nothing.
    """

    def __init__(self, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"the 2D outputs' memory budget must be >= 0 bytes, got {max_bytes}")
        self.max_bytes = max_bytes
        self.bytes = 0
        self._frames: dict[str, dict[str, Tensor]] = {}

    def __len__(self) -> int:
        return len(self._frames)

    def outputs(
        self,
        frames: Sequence[str] | None,
        image: Tensor,
        forward: Callable[[Tensor], dict[str, Tensor]],
    ) -> dict[str, Tensor]:
        """``forward(image)`` for the (B, 3, H, W) ``image`` of the B named ``frames``.

        A batch whose frames are all kept is stacked from them (each (C, h, w) output back to
        (B, C, h, w)); any other batch runs ``forward`` and keeps the frames that fit.
        ``frames=None`` (or a budget of 0) only runs ``forward``.
        """
        if frames is None or not self.max_bytes:
            return forward(image)
        if len(frames) != image.shape[0]:
            raise ValueError(f"{len(frames)} frame names for a batch of {image.shape[0]} images")
        kept = [self._frames.get(name) for name in frames]
        if all(k is not None for k in kept):
            return {key: torch.stack([k[key] for k in kept]).to(image.device) for key in kept[0]}
        out = forward(image)
        for b, name in enumerate(frames):
            if name in self._frames:
                continue
            # in host memory (a GPU's is the model's); a copy, as a view would keep the whole
            # batch's storage alive
            sample = {key: value[b].detach().to("cpu", copy=True) for key, value in out.items()}
            size = sum(v.numel() * v.element_size() for v in sample.values())
            if self.bytes + size > self.max_bytes:
                break
            self._frames[name] = sample
            self.bytes += size
        return out
