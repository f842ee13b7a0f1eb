"""How much a rounding-sized difference grows in the first 2D training steps.

Usage: ``python benchmarks/sensitivity2d.py [--steps 10] [override ...]`` (train.py overrides).

Two copies of the 2D stage's model (``train.py stage=2d``'s config), one with every weight
moved by one float32 ulp, train on the same real batches (the first training frames, in
order) with the same dropout masks; printed per arm: the relative distance of their weights,
``||w - w'|| / ||w||``, and the largest weight difference, after ``--steps`` steps. An arm
changes the start or the optimizer of both copies alike (as it would for every variant):
``adam`` (the default: Adam, eps 1e-8, the configured LR), ``adam-eps1e-6``, ``warmup`` (LR
ramped linearly from 0 over 100 steps), ``default-init`` (PyTorch's default init for the
panoptic branches' convolutions but their last ones, instead of the official N(0, 0.001^2)).
A fast growth is the knife-edge of early training: what float32 / bf16 or machine
differences start from.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torch.utils.data import default_collate

import buol.precision  # noqa: F401 - registers ${buol.precision:}
from buol.lit.common import total_loss
from buol.lit.frozen2d import model_spec

CONF = Path(__file__).resolve().parents[1] / "conf"
ARMS = {"adam": {}, "adam-eps1e-6": {"eps": 1e-6}, "warmup": {"warmup": 100},
        "default-init": {"default_init": True}}


def default_init(model: torch.nn.Module) -> None:
    """PyTorch's default init for the panoptic branches' convolutions instead of the official
    N(0, 0.001^2), all but each head's last 1x1 convolution."""
    for branch in (model.semantic, model.instance):
        last = {id(head[-1]) for head in branch.heads.values()}
        for m in branch.modules():
            if isinstance(m, torch.nn.Conv2d) and id(m) not in last:
                m.reset_parameters()


def one_ulp(model: torch.nn.Module) -> None:
    """Move every float weight by one ulp towards +inf."""
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.nextafter(p, torch.full_like(p, float("inf"))))


def distance(a: torch.nn.Module, b: torch.nn.Module) -> tuple[float, float]:
    pa = torch.cat([p.detach().reshape(-1) for p in a.parameters()])
    pb = torch.cat([p.detach().reshape(-1) for p in b.parameters()])
    return float((pa - pb).norm() / pa.norm()), float((pa - pb).abs().max())


def worst(a, b, count: int = 3) -> list[str]:
    """The parameters with the largest relative difference ||p - p'|| / ||p||."""
    other = dict(b.model.named_parameters())
    rel = {
        n: float((p - other[n]).norm() / p.norm().clamp_min(1e-12))
        for n, p in a.model.named_parameters()
    }
    return [f"{n} {v:.2g}" for n, v in sorted(rel.items(), key=lambda kv: -kv[1])[:count]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--arms", nargs="+", choices=list(ARMS), default=list(ARMS))
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=["stage=2d", *args.overrides])
    torch.set_flush_denormal(True)
    torch.manual_seed(cfg.seed)
    datamodule = instantiate(cfg.data)
    datamodule.setup("fit")
    dataset = datamodule.datasets["train"]
    dataset.volumes = False
    b = datamodule.batch_size
    batches = [default_collate([dataset[i] for i in range(s * b, (s + 1) * b)])
               for s in range(args.steps)]  # fmt: skip
    spec = model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True))
    base = instantiate(cfg.model.stage2d, model_config=spec)
    lr = float(cfg.model.stage2d.optimizer.lr)
    print(f"{args.steps} steps, batch {b}, lr {lr}, seed {cfg.seed}, one-ulp start difference")
    for arm in args.arms:
        options = dict(ARMS[arm])
        warmup = options.pop("warmup", 0)
        start = copy.deepcopy(base)
        if options.pop("default_init", False):
            torch.manual_seed(cfg.seed)
            default_init(start.model)
        pair = [copy.deepcopy(start), copy.deepcopy(start)]
        one_ulp(pair[1].model)
        optimizers = [torch.optim.Adam(m.parameters(), lr=lr, **options) for m in pair]
        for step, batch in enumerate(batches):
            for module, optimizer in zip(pair, optimizers):
                for group in optimizer.param_groups:
                    group["lr"] = lr * min(1.0, (step + 1) / warmup) if warmup else lr
                torch.manual_seed(step)  # the same dropout masks in both copies
                loss = total_loss(module.model_step(batch)[0])
                loss.backward()
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
        rel, top = distance(pair[0].model, pair[1].model)
        print(f"{arm:14s} after {args.steps} steps: ||w - w'|| / ||w|| = {rel:.3g}, "
              f"max |w - w'| = {top:.3g}; largest in: {', '.join(worst(*pair))}",
              flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
