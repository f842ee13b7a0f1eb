"""Resumable checkpoints that survive crashes: atomic writes, periodic saves, SIGTERM / SIGINT.

Lightning 2.6 writes a checkpoint through fsspec: a temporary file in the system temp dir, then
``shutil.move``, which is a plain copy onto the destination when /tmp is another file system, so
a kill during the save truncates the previous checkpoint. Its ``ModelCheckpoint(save_top_k=0,
save_last=True)`` writes ``last.ckpt`` only when training ends, and on SIGTERM it only stops
(it sets a flag and raises ``SIGTERMException`` after the current batch); SIGINT raises
``KeyboardInterrupt`` wherever the main thread is. ``ResumableCheckpoint`` replaces both.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from buol.atomic import atomic_write

log = logging.getLogger("buol")


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` into a temporary file next to the destination, fsync, ``os.replace``: the
    destination always holds a complete checkpoint (the old one until the new one is on disk)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options=None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO.save_checkpoint takes no storage_options")

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                torch.save(checkpoint, handle)

        atomic_write(path, write)
