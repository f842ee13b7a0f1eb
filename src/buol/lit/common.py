"""Pieces shared by the two LightningModules: loss checking, optimizer wiring, metric logging."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from torch import Tensor


def plain(value):
    """``value`` with OmegaConf containers turned into dicts and lists.

    Hydra hands dict arguments to constructors as ``DictConfig``; saved as hyperparameters they
    would make every checkpoint fail ``torch.load(weights_only=True)``, which Lightning uses
    when resuming (``ckpt_path=``).
    """
    if isinstance(value, DictConfig | ListConfig):
        return OmegaConf.to_container(value, resolve=True)
    return value


def total_loss(losses: Mapping[str, Tensor]) -> Tensor:
    """Sum of the named losses; stops with a message naming every non-finite loss."""
    bad = [name for name, value in losses.items() if not torch.isfinite(value).all()]
    if bad:
        values = ", ".join(f"{name}={losses[name].detach().float().item():.4g}" for name in bad)
        raise FloatingPointError(
            f"non-finite loss: {values}. Lower the learning rate or check the inputs of "
            "these terms."
        )
    return torch.stack([value for value in losses.values()]).sum()


def log_training_loss(module, losses: Mapping[str, Tensor], batch_size: int) -> Tensor:
    """Log every named loss as ``train/<name>`` plus their sum ``train/loss``; return the sum."""
    loss = total_loss(losses)
    module.log_dict({f"train/{k}": v.detach() for k, v in losses.items()}, batch_size=batch_size)
    module.log("train/loss", loss.detach(), prog_bar=True, batch_size=batch_size)
    return loss


def build_optimizers(
    parameters,
    optimizer: Callable[..., torch.optim.Optimizer],
    scheduler: Callable[..., object] | None,
    total_steps: int,
) -> dict:
    """Optimizer from its partial and an optional per-step scheduler.

    Polynomial schedulers get ``total_iters`` = the trainer's step budget when not configured.
    """
    opt = optimizer(params=[p for p in parameters if p.requires_grad])
    if scheduler is None:
        return {"optimizer": opt}
    kwargs = {}
    keywords = getattr(scheduler, "keywords", {})
    func = getattr(scheduler, "func", None)
    if func is torch.optim.lr_scheduler.PolynomialLR and "total_iters" not in keywords:
        kwargs["total_iters"] = max(int(total_steps), 1)
    sched = scheduler(opt, **kwargs)
    sched.follows_budget = "total_iters" in kwargs  # see follow_budget
    return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def follow_budget(trainer) -> None:
    """Re-aim budget-derived ``PolynomialLR`` schedules at this run's step budget.

    Resuming restores the scheduler's ``total_iters`` from the checkpoint; resumed with a larger
    budget, a finished stage then kept lr = 0 (the decay is multiplicative: 0 stays 0) and its
    weights never changed. The lr is set in closed form for the new budget: as if the run had
    been planned with it, from the steps already taken. Call after the checkpoint is restored
    (``on_train_start``).
    """
    total = max(int(trainer.estimated_stepping_batches), 1)
    for config in trainer.lr_scheduler_configs:
        sched = config.scheduler
        if not getattr(sched, "follows_budget", False) or sched.total_iters == total:
            continue
        sched.total_iters = total
        lrs = sched._get_closed_form_lr()
        for group, lr in zip(sched.optimizer.param_groups, lrs, strict=True):
            group["lr"] = lr
        sched._last_lr = list(lrs)
