"""Test helper: a Lightning callback that signals its own process at a given optimizer step,
so that the kill / preemption tests stop a real ``train.py`` at a deterministic point."""

from __future__ import annotations

import os
import signal

from lightning.pytorch import Callback


class SignalAt(Callback):
    """Send ``signum`` (a name such as ``"SIGKILL"``) after optimizer step ``step``, to this
    process or, with ``group``, to its whole process group (DataLoader workers included, as a
    terminal's Ctrl+C or SLURM does)."""

    def __init__(self, step: int, signum: str = "SIGKILL", group: bool = False) -> None:
        self.step, self.signum, self.group = step, getattr(signal, signum), group

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            if self.group:
                os.killpg(os.getpgid(0), self.signum)
            else:
                os.kill(os.getpid(), self.signum)
