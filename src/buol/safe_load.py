"""Loading a checkpoint never runs code, and what it stores never chooses what gets built.

``torch.load(weights_only=False)`` unpickles any object, so a downloaded checkpoint crafted with
a ``__reduce__`` ran its command as the user before buol looked at the file. Every checkpoint
buol reads (``ckpt=``, ``ckpt_path=``, ``ckpt_2d=``, the 2D cache, ``eval.py`` and Lightning's
resume through ``buol.checkpointing.AtomicCheckpointIO``) goes through :func:`load_checkpoint`:
``weights_only=True``, which builds tensors, containers and plain values only; a file that needs
any other type is refused, naming the file and the types. ``trust_checkpoint=true`` loads it
with ``weights_only=False`` anyway, for a file the user trusts.

Weights-only loading is not enough by itself: a plain dict stored as hyperparameters is rebuilt
into a model (the frozen 2D model of the 3D stage), and Hydra instantiates any ``_target_``
nested in the keyword arguments it is given. :func:`check_model_spec` holds a stored model spec
to the rule of all configuration buol did not compose (``buol.config_guard``): plain data
without Hydra keys, no value naming a callable, and the class this run's config builds (one
that a config file of buol names).
"""

from __future__ import annotations

import logging
import pickle
import re
from pathlib import Path
from typing import Any

import torch

from buol.config_guard import names_callable, project_targets

log = logging.getLogger("buol")
TRUST_OPTION = "trust_checkpoint=true"
# Types a buol checkpoint may hold beyond torch's weights-only defaults (tensors, dicts, lists,
# tuples, str / int / float / bool / None, OrderedDict, torch.Size, dtypes). None are needed:
# the hyperparameters are stored as plain containers (``buol.lit.common.plain``), and the
# last.ckpt / model2d.ckpt / model3d.ckpt of both stages load with torch's defaults
# (``torch.serialization.get_unsafe_globals_in_checkpoint`` lists nothing for a tiny run's;
# the resume, predict and DDP tests load theirs through this rule).
ALLOWED_GLOBALS: tuple[type, ...] = ()
# Settings of the 2D model the 3D stage depends on: a stored spec that differs in one of them
# was trained for another variant or data scale and cannot be lifted correctly.
SPEC_MUST_MATCH = ("target", "num_classes", "num_planes", "image_size")
_PLAIN = (str, int, float, bool, type(None))


class CheckpointError(ValueError):
    """A checkpoint buol cannot use; the message names the file and why."""


class UnsafeCheckpoint(CheckpointError):
    """A checkpoint whose unpickling needs types outside the allow-list (it could run code)."""


def _label(path: Path, option: str | None) -> str:
    return f"{option}={path}" if option else f"checkpoint {path}"


def _offending(path: Path, err: Exception) -> list[str]:
    """Dotted names of the globals ``path`` needs that weights-only loading does not allow."""
    try:  # reads the pickle's opcodes; builds nothing
        with torch.serialization.safe_globals(list(ALLOWED_GLOBALS)):
            names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    except Exception:  # noqa: BLE001 - not a zip checkpoint: fall back to torch's message
        names = []
    return names or re.findall(r"GLOBAL ([\w.]+)", str(err))


def load_checkpoint(
    path: str | Path, *, trust: bool = False, mmap: bool = False, option: str | None = None
) -> Any:
    """A checkpoint's contents, on the CPU, unpickled without running code.

    Args:
        path: the checkpoint file.
        trust: ``trust_checkpoint``: load with ``weights_only=False`` (any object; only for a
            file the user trusts).
        mmap: memory-map the tensors instead of reading them.
        option: the option the user gave the file with (``ckpt``, ``ckpt_path``...), named in
            the messages.

    Raises:
        FileNotFoundError: no such file.
        UnsafeCheckpoint: the file holds types outside the weights-only set and ``trust`` is off.
        CheckpointError: any other unreadable file (truncated, not a torch checkpoint).
    """
    path, label = Path(path), _label(Path(path), option)
    if not path.is_file():
        raise FileNotFoundError(f"{label}: checkpoint not found")
    if trust:
        log.warning("%s: %s, loaded with weights_only=False (it can run code)", label, TRUST_OPTION)
        return torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    try:
        with torch.serialization.safe_globals(list(ALLOWED_GLOBALS)):
            return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as err:
        names = _offending(path, err)
        if not names:
            raise CheckpointError(f"{label} cannot be read: {err}") from None
        raise UnsafeCheckpoint(
            f"{label} refused: loading it would create {', '.join(sorted(set(names)))}, types "
            "that buol checkpoints never hold, so unpickling it could run code. If you trust "
            f"where the file comes from, add {TRUST_OPTION} to load it anyway"
        ) from None
    except Exception as err:  # noqa: BLE001 - truncated zip, not a checkpoint at all, ...
        raise CheckpointError(f"{label} cannot be read: {type(err).__name__}: {err}") from None


def check_plain(value: Any, source: str, where: str = "") -> None:
    """Raise naming ``source`` unless ``value`` is plain data (dicts with str keys, lists,
    tuples, str / int / float / bool / None) without Hydra's ``_key_`` instructions and without
    a string naming a callable (``buol.config_guard.names_callable``)."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str) or (key.startswith("_") and key.endswith("_")):
                raise CheckpointError(
                    f"{source} stores the key {key!r} at {where or 'the top'}: a checkpoint "
                    "cannot choose what gets built"
                )
            check_plain(item, source, f"{where}.{key}" if where else key)
    elif isinstance(value, list | tuple):
        for index, item in enumerate(value):
            check_plain(item, source, f"{where}[{index}]")
    elif not isinstance(value, _PLAIN):
        raise CheckpointError(f"{source} stores a {type(value).__name__} at {where}")
    elif names_callable(value):
        raise CheckpointError(
            f"{source} stores {value!r} at {where}, which names a callable: a checkpoint "
            "cannot choose what gets built"
        )


def check_model_spec(stored: Any, expected: dict | None, source: str) -> None:
    """Raise naming ``source`` if a stored model spec (``{"target": dotted.path, **kwargs}``)
    could build anything but this run's model: plain data only, a class of buol, and the
    ``SPEC_MUST_MATCH`` settings of ``expected`` (this run's spec; None: any buol model)."""
    if not isinstance(stored, dict) or not isinstance(stored.get("target"), str):
        raise CheckpointError(f"{source} does not store a model spec with a 'target' class")
    check_plain({k: v for k, v in stored.items() if k != "target"}, source)
    if not stored["target"].startswith("buol.") or stored["target"] not in project_targets():
        raise CheckpointError(
            f"{source} would build {stored['target']!r}: only buol's own models (named by its "
            "config files) are rebuilt"
        )
    if expected:
        keys = [k for k in SPEC_MUST_MATCH if k in stored or k in expected]
        problems = [
            f"{k}={stored.get(k)!r} (this run expects {expected.get(k)!r})"
            for k in keys
            if stored.get(k) != expected.get(k)
        ]
        if problems:
            raise CheckpointError(f"{source} is incompatible with this run: " + "; ".join(problems))


def check_choices(stored: dict, expected: dict, source: str, hint: str = "") -> None:
    """Raise naming ``source`` if a stored setting (``grouping``, ``dataset``...) differs from
    this run's value of it; settings the checkpoint does not store are not checked."""
    for key, value in expected.items():
        if key in stored and stored[key] != value:
            raise CheckpointError(
                f"{source} was trained with {key}={stored[key]!r}, this run has {value!r}{hint}"
            )
