"""2D training-step time of `make train`'s 2D stage, old loader against new, in one process.

Usage: ``python benchmarks/step2d.py [--frames 80] [--epochs 3] [--rounds 2] [override ...]``
(overrides as for ``train.py``, e.g. ``trainer.precision=bf16-mixed``);
``python benchmarks/step2d.py --samples 40``: only the loader's CPU time per sample;
``python benchmarks/step2d.py --interleave --frames 48 --epochs 12``: one fit whose epochs
alternate between the two loaders, the A/B least exposed to a changing machine load.

Each arm is a Lightning fit of the 2D stage as ``train.py stage=2d`` builds it (the train.yaml
config: data, model, trainer, seed), on the first ``--frames`` training frames for ``--epochs``
epochs, no validation. Arms alternate (old, new, new, old, ...) so machine noise hits both
alike; step time is the wall time between the ends of two consecutive training batches (model,
loss, backward, optimizer, Lightning and any wait for the loader), the first batch of a fit left
out. Arms:

- ``old``: the loader before the sample cache (every 2D sample read with all three volumes
  and built again in every epoch);
- ``new``: the default loader (``data.cache_2d_samples``): the 2D training samples built
  before the first step (geometry volume only, one process per thread), kept in memory and
  served from there in the training process (no worker process: ``InProcessLoader``);
- ``model`` (``--arms old new model``): no Lightning, no scheduler, the cached batches: the
  model's forward, loss, backward and Adam step alone, the floor of a step (its losses
  differ from the fits' after the first step: the LR schedule is not stepped).

Both arms train from the same seed; the script also prints the largest difference between
their per-step training losses (0 when the new loader gives the same batches bit for bit).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import gc
import os
import statistics
import time
from pathlib import Path

import lightning as L
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from omegaconf import OmegaConf

import buol.data.dataset as dataset_module
import buol.precision  # noqa: F401 - registers ${buol.precision:}
from buol.lit.common import total_loss
from buol.lit.frozen2d import model_spec

CONF = Path(__file__).resolve().parents[1] / "conf"
ARMS = ("old", "new", "model")


class StepTimer(L.Callback):
    """(epoch, seconds since the previous batch end, training loss) of every batch but the first."""

    def __init__(self) -> None:
        self.steps: list[tuple[int, float, float]] = []
        self._last: float | None = None
        self.fit_seconds = 0.0  # trainer.fit, the cache fill included
        self.cpu_seconds = 0.0  # CPU time of the fit: main process and loader workers

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        now = time.perf_counter()
        loss = float(outputs["loss"]) if isinstance(outputs, dict) else float(outputs)
        if self._last is not None:
            self.steps.append((trainer.current_epoch, now - self._last, loss))
        self._last = now


@contextlib.contextmanager
def old_reader(active: bool):
    """While active, the dataset reads every frame with all its volumes (the old loader)."""
    original = dataset_module.read_frame
    if active:
        dataset_module.read_frame = functools.partial(_read_all, original)
    try:
        yield
    finally:
        dataset_module.read_frame = original


def _read_all(read, *args, volumes=True, **kwargs):
    return read(*args, volumes=True, **kwargs)


def model_only(module, datamodule, epochs: int, precision: str) -> StepTimer:
    """The ``model`` arm: forward, loss, backward and optimizer of ``module`` in a plain loop
    over the cached batches (no Lightning, no loader process); what a step cannot go below."""
    timer = StepTimer()
    datamodule.setup("fit")
    optimizer = module.optimizer_factory(params=module.parameters())
    module.train()
    bf16 = precision.startswith("bf16")
    loader = datamodule.train_dataloader()
    for epoch in range(epochs):
        for batch in loader:
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                loss = total_loss(module.model_step(batch)[0])
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            now = time.perf_counter()
            if timer._last is not None:
                timer.steps.append((epoch, now - timer._last, float(loss)))
            timer._last = now
    return timer


def fit(cfg, arm: str, epochs: int) -> StepTimer:
    """One 2D-stage fit of ``arm``; returns its timer."""
    torch.set_flush_denormal(True)  # as buol.pipeline.run
    L.seed_everything(cfg.seed, workers=True)
    datamodule = instantiate(cfg.data, cache_2d_samples=arm != "old")
    datamodule.prepare_data()
    module = instantiate(
        cfg.model.stage2d,
        model_config=model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True)),
    )
    if arm == "model":
        datamodule.volumes = False
        start, cpu = time.perf_counter(), _cpu_seconds()
        timer = model_only(module, datamodule, epochs, str(cfg.trainer.precision))
        timer.fit_seconds, timer.cpu_seconds = time.perf_counter() - start, _cpu_seconds() - cpu
        return timer
    timer = StepTimer()
    trainer = instantiate(
        cfg.trainer, max_epochs=epochs, limit_val_batches=0, num_sanity_val_steps=0,
        callbacks=[timer], logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False,
    )  # fmt: skip
    datamodule.volumes = False  # as buol.pipeline._fit_2d
    start, cpu = time.perf_counter(), _cpu_seconds()
    with old_reader(arm == "old"):
        trainer.fit(module, datamodule=datamodule)
    timer.fit_seconds = time.perf_counter() - start
    del trainer, datamodule  # stops the loader workers, so that their CPU time is counted
    gc.collect()
    timer.cpu_seconds = _cpu_seconds() - cpu
    return timer


def _cpu_seconds() -> float:
    """CPU time of this process (all threads) and of its finished children (loader workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def sample_costs(cfg, count: int) -> None:
    """CPU time of one 2D sample, one thread: the old read + build, the new read + build +
    pack (each frame once, before the first step) and the new cache hit; frames alternate."""
    torch.set_num_threads(1)
    datamodule = instantiate(cfg.data)
    datamodule.setup("fit")
    dataset = datamodule.datasets["train"]
    dataset.volumes, dataset.cache_2d = False, True
    times: dict[str, list[float]] = {"old": [], "new (build)": [], "new (cached)": []}
    for i in range(count):
        with old_reader(True):
            start = time.process_time()
            dataset._build(i)
            times["old"].append(time.process_time() - start)
        start = time.process_time()
        dataset.cache.put(i, dataset._build(i))
        times["new (build)"].append(time.process_time() - start)
        start = time.process_time()
        dataset[i]
        times["new (cached)"].append(time.process_time() - start)
    print(f"CPU ms per 2D sample (median of {count} frames, one thread):")
    for name, t in times.items():
        print(f"  {name:13s} {1000 * statistics.median(t):6.1f}")


class Alternating(L.LightningDataModule):
    """Training batches of the old loader in even epochs, of the new one in odd epochs."""

    def __init__(self, old, new) -> None:
        super().__init__()
        self.old, self.new = old, new

    def train_dataloader(self):
        epoch = self.trainer.current_epoch if self.trainer is not None else 0
        return (self.old if epoch % 2 == 0 else self.new).train_dataloader()


def interleaved(cfg, epochs: int) -> None:
    """One fit whose epochs alternate between the old and the new loader (reloaded every
    epoch): both see the same machine load within seconds. The first step of every epoch
    (the old loader's worker start) is left out of both."""
    torch.set_flush_denormal(True)
    L.seed_everything(cfg.seed, workers=True)
    loaders = {}
    for arm in ARMS[:2]:
        loaders[arm] = instantiate(cfg.data, cache_2d_samples=arm != "old")
        loaders[arm].prepare_data()
        loaders[arm].volumes = False
    module = instantiate(
        cfg.model.stage2d,
        model_config=model_spec(OmegaConf.to_container(cfg.model.stage2d.model, resolve=True)),
    )
    timer = StepTimer()
    trainer = instantiate(
        cfg.trainer, max_epochs=epochs, limit_val_batches=0, num_sanity_val_steps=0,
        callbacks=[timer], logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False,
        reload_dataloaders_every_n_epochs=1,
    )  # fmt: skip
    loaders["new"].setup("fit")
    with old_reader(True):  # the new loader's samples come from its cache, filled here
        loaders["new"].train_dataloader()
        trainer.fit(module, datamodule=Alternating(loaders["old"], loaders["new"]))
    seen, steps = set(), {"old": [], "new": []}
    for epoch, seconds, _ in timer.steps:
        if epoch in seen:  # not the first step of the epoch
            steps["old" if epoch % 2 == 0 else "new"].append(seconds)
        seen.add(epoch)
    med = {arm: statistics.median(t) for arm, t in steps.items()}
    print(f"interleaved, {epochs} epochs: median step old {med['old']:.3f} s "
          f"({len(steps['old'])} steps), new {med['new']:.3f} s ({len(steps['new'])} steps); "
          f"old / new {med['old'] / med['new']:.2f}x")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=80, help="training frames (epoch size)")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=2, help="fits per arm")
    parser.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS[:2]))
    parser.add_argument("--samples", type=int, default=0,
                        help="only time the loader's sample construction on this many frames")
    parser.add_argument("--interleave", action="store_true",
                        help="one fit, epochs alternating between the old and the new loader")
    parser.add_argument("overrides", nargs="*", help="train.py overrides")
    args = parser.parse_args()
    overrides = ["stage=2d", f"+data.limit_frames={{train: {args.frames}, val: 8}}"]
    with initialize_config_dir(str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=overrides + args.overrides)
    if args.samples:
        return sample_costs(cfg, args.samples)
    if args.interleave:
        return interleaved(cfg, args.epochs)
    arms = tuple(args.arms)
    runs: dict[str, list[StepTimer]] = {arm: [] for arm in arms}
    for r in range(args.rounds):
        for arm in arms if r % 2 == 0 else arms[::-1]:
            start = time.perf_counter()
            runs[arm].append(fit(cfg, arm, args.epochs))
            print(f"round {r} {arm}: {time.perf_counter() - start:.1f} s", flush=True)
    print(f"\n{args.frames} frames x {args.epochs} epochs, batch {cfg.data.batch_size}, "
          f"precision {cfg.trainer.precision}, {torch.get_num_threads()} threads, "
          f"{cfg.data.num_workers} loader worker(s), {args.rounds} fits per arm")  # fmt: skip
    med: dict[str, dict[str, float]] = {}
    for arm, timers in runs.items():
        steps = [s for t in timers for s in t.steps]
        first = [s[1] for s in steps if s[0] == 0]
        later = [s[1] for s in steps if s[0] > 0]
        med[arm] = {"epoch 1": statistics.median(first), "later": statistics.median(later),
                    "mean": statistics.fmean(s[1] for s in steps),
                    "fit": statistics.fmean(t.fit_seconds for t in timers),
                    "cpu": statistics.fmean(t.cpu_seconds for t in timers)}  # fmt: skip
        print(f"{arm}: median step {med[arm]['epoch 1']:.3f} s in epoch 1, "
              f"{med[arm]['later']:.3f} s in epochs 2+; mean over all steps "
              f"{med[arm]['mean']:.3f} s; trainer.fit {med[arm]['fit']:.1f} s wall, "
              f"{med[arm]['cpu']:.1f} CPU-s")  # fmt: skip
    for arm in arms[1:]:
        ratios = ", ".join(f"{k} {med[arms[0]][k] / med[arm][k]:.2f}x" for k in med[arm])
        print(f"{arms[0]} / {arm}: {ratios}")
    first = [s[2] for s in runs[arms[0]][0].steps]
    for arm in arms:
        gaps = [max(abs(a - s[2]) for a, s in zip(first, t.steps)) for t in runs[arm]]
        print(f"largest per-step training-loss difference, {arm} fits against the first "
              f"{arms[0]} fit: {', '.join(f'{g:.3g}' for g in gaps)}")  # fmt: skip


if __name__ == "__main__":
    main()
