"""Re-estimating BatchNorm statistics after training ("precise BN").

A BatchNorm layer's running statistics are an exponential average (momentum 0.1) over the last
few dozen training steps, taken while the weights still move: after a short schedule they lag
behind the final weights, and the model in eval mode (the frozen 2D model of the 3D stage)
differs from the one that was trained. Recomputing them with the final weights, as the plain
average over a fixed set of training batches, removes the lag. Only the BatchNorm layers are
put in train mode for it: dropout stays off, so each layer sees the inputs it will normalise
in eval mode, and nothing draws from the RNG.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable

import torch
from torch import Tensor, nn


def batchnorm_layers(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm layer of ``model`` that tracks running statistics."""
    return [
        m
        for m in model.modules()
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats
    ]


@torch.no_grad()
def recalibrate_batchnorm(model: nn.Module, inputs: Iterable[Tensor]) -> int:
    """Set every BatchNorm's running mean and variance to the average of its batch statistics
    over ``inputs`` (momentum None: a cumulative average), without gradients; the BatchNorm
    layers in train mode, every other module (dropout) in eval mode.

    Args:
        model: called as ``model(x)`` for each ``x`` of ``inputs``.
        inputs: batches, e.g. (B, 3, H, W) float images; B > 1.

    Returns:
        The number of batches used (0: nothing changed).

    The mode of every module and every layer's momentum are restored.
    """
    layers = batchnorm_layers(model)
    batches = iter(inputs)
    first = next(batches, None)
    if not layers or first is None:  # nothing to re-estimate from: keep the training statistics
        return 0
    modes = {m: m.training for m in model.modules()}
    momenta = [m.momentum for m in layers]
    model.eval()
    for m in layers:
        m.reset_running_stats()
        m.momentum, m.training = None, True
    count = 0
    for x in itertools.chain([first], batches):
        model(x)
        count += 1
    for m, momentum in zip(layers, momenta):
        m.momentum = momentum
    for m, training in modes.items():
        m.training = training
    return count
