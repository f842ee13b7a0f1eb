"""The cache of trained 2D models shared by every run: ``<cache_dir>/stage2d/<key>/``.

An entry folder holds ``model2d.ckpt`` (weights only, the frozen model of the 3D stage),
``val_metrics_2d.json`` (its last validation scores, such as ``val/miou_th``), ``.lock`` and
``last_used`` (touched on every reuse, for pruning). Runs with the same key (same 2D config,
data, seed, 2D budget and trainer config, precision included: ``stage2d_key``) coordinate
through the lock: the first one trains and publishes the checkpoint atomically (temporary file
in the entry folder, fsync, ``os.replace``); the others wait on the lock, then find the entry
and reuse it. A cached file that no longer loads is retrained and replaced, with a warning
naming it.

Pruning: ``python -m buol.stage2d_cache [--cache-dir DIR] [--older-than DAYS] [--dry-run]``
deletes entries not used for DAYS days (all entries with ``--older-than 0``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import shutil
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from buol.atomic import file_lock, remove_stale_temps
from buol.lit.stage2d import STAGE_KEY
from buol.safe_load import CheckpointError, check_model_spec, load_checkpoint

log = logging.getLogger("buol")
MODEL = "model2d.ckpt"
METRICS = "val_metrics_2d.json"  # the last validation of the 2D model (val/iou/<name>, ...)
# Data options that change neither the bytes read nor the 2D model: loader processes, batch
# size (the stage's own batch size is in the budget), the data check, regeneration requests.
_DATA_IGNORED = {"num_workers", "batch_size", "check", "check_workers"}


def _container(node) -> dict:
    return OmegaConf.to_container(node, resolve=True)


def stage2d_key(cfg: DictConfig) -> str:
    """Hash (16 hex digits of SHA-1) of everything that determines the 2D checkpoint: the 2D
    model config (``model.stage2d``); the data config (``root`` made absolute; ``_DATA_IGNORED``
    and the generator's ``workers`` / ``regenerate`` / ``default_root`` left out; the synthetic
    generator's ``VERSION`` added); the seed; the 2D budget (``budget.stage2d``); and the
    trainer config (``precision``, ``accelerator``, ``devices``, ...: all but
    ``enable_progress_bar``)."""
    data = {k: v for k, v in _container(cfg.data).items() if k not in _DATA_IGNORED}
    if data.get("root") is not None:  # "./data/x" and its absolute spelling are one dataset
        data["root"] = str(Path(data["root"]).resolve())
    if isinstance(data.get("synthetic"), dict):  # generator processes do not change the data
        from buol.data.synthetic.generate import VERSION

        ignored = {"workers", "regenerate", "default_root"}
        data["synthetic"] = {k: v for k, v in data["synthetic"].items() if k not in ignored}
        data["synthetic"]["version"] = VERSION  # new generator bytes: a new 2D checkpoint
    trainer = {k: v for k, v in _container(cfg.trainer).items() if k != "enable_progress_bar"}
    payload = {
        "stage2d": _container(cfg.model.stage2d),
        "data": data,
        "seed": cfg.seed,
        "budget": _container(cfg.budget.stage2d),
        "trainer": trainer,
    }
    return hashlib.sha1(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def entry_path(cfg: DictConfig) -> Path:
    """``<cache_dir>/stage2d/<key>/model2d.ckpt`` of this run's 2D config."""
    return Path(cfg.paths.cache_dir) / "stage2d" / stage2d_key(cfg) / MODEL


def is_rank_zero() -> bool:
    """Whether this process is the job's first (or only) process. Launched DDP ranks share the
    job's cache decision and must not wait on a lock their rank 0 holds while it waits on them.
    The variables are those Lightning reads for its ranks: torchrun / Lightning's launcher set
    RANK and LOCAL_RANK, SLURM tasks (srun, submitit with tasks_per_node > 1) only SLURM_PROCID,
    LSF's jsrun JSM_NAMESPACE_RANK."""
    names = ("RANK", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK")
    return all(os.environ.get(v, "0") == "0" for v in names)


@contextmanager
def claim(model: Path, timeout: float) -> Iterator[None]:
    """Hold the entry's lock (rank zero only); leftovers of crashed writers are removed."""
    if not is_rank_zero():
        yield
        return
    what = f"the cached 2D model {model} (another run is training it)"
    with file_lock(model.parent / ".lock", timeout, what=what):
        remove_stale_temps(model.parent)
        for old in model.parent.glob("model2d.tmp*"):  # temporaries of versions before 0.2
            old.unlink(missing_ok=True)
        yield


def problem(model: Path) -> str | None:
    """Why the cached checkpoint cannot be used (None when it loads as a Stage2D checkpoint).
    The lookup follows the rule of every checkpoint (``buol.safe_load``), never trusted: a file
    that needs more than weights-only unpickling, or whose stored model spec could choose what
    gets built (``check_model_spec``), is retrained."""
    try:
        ckpt = load_checkpoint(model, mmap=True)
    except (CheckpointError, OSError) as err:
        return f"it cannot be read ({type(err).__name__}: {err})"
    if not isinstance(ckpt, dict) or ckpt.get(STAGE_KEY) != "2d" or "state_dict" not in ckpt:
        return "it is not a Stage2D checkpoint"
    hparams = ckpt.get("hyper_parameters")
    try:
        spec = hparams.get("model_config") if isinstance(hparams, dict) else None
        check_model_spec(spec, None, f"cached 2D model {model}")
    except CheckpointError as err:
        return f"its stored model spec is refused ({err})"
    return None


def lookup(model: Path) -> Path | None:
    """The cached checkpoint when present and loadable, else None (a broken one is reported)."""
    if not model.is_file():
        return None
    why = problem(model)
    if why is not None:
        log.warning("cached 2D model %s is unusable: %s; training it again", model, why)
        return None
    (model.parent / "last_used").touch()
    return model


def link_into(run_dir: Path, model: Path) -> Path:
    """``<run_dir>/model2d.ckpt`` (and ``val_metrics_2d.json``) as hard links to the cached
    files (no second 50 MB copy; they outlive pruning of the cache); symbolic links when the two
    folders are on different file systems."""
    for name in (MODEL, METRICS):  # METRICS: absent in entries written before it existed
        source, target = model.parent / name, run_dir / name
        if name == METRICS and not source.is_file():
            continue
        target.unlink(missing_ok=True)
        try:
            os.link(source, target)
        except OSError:
            target.symlink_to(source.absolute())
    return run_dir / MODEL


def _entries(cache_dir: Path) -> list[tuple[Path, float]]:
    """(entry folder, seconds since its last use) of every cache entry."""
    out, now = [], time.time()
    for folder in sorted((cache_dir / "stage2d").glob("*/")):
        stamps = [p.stat().st_mtime for p in (folder / "last_used", folder / MODEL) if p.exists()]
        out.append((folder, now - max(stamps, default=folder.stat().st_mtime)))
    return out


def prune(cache_dir: str | os.PathLike, older_than_days: float, dry_run: bool = False) -> list:
    """Delete the entries not used for ``older_than_days`` days; entries being trained (locked)
    are kept. Returns the deleted (or, with ``dry_run``, deletable) folders."""
    deleted = []
    for folder, age in _entries(Path(cache_dir)):
        if age < older_than_days * 86400:
            continue
        try:
            with file_lock(folder / ".lock", 0, what="a 2D cache entry"):
                if not dry_run:
                    shutil.rmtree(folder)
        except TimeoutError:
            log.warning("%s is in use by a running job; kept", folder)
            continue
        deleted.append(folder)
    return deleted


def main(argv: list[str] | None = None) -> int:
    """``python -m buol.stage2d_cache``: list the 2D cache, or prune it."""
    parser = argparse.ArgumentParser(prog="python -m buol.stage2d_cache", description=__doc__)
    root = os.environ.get("BUOL_ROOT", ".")
    parser.add_argument("--cache-dir", type=Path, default=Path(root) / "cache")
    parser.add_argument(
        "--older-than",
        type=float,
        default=None,
        metavar="DAYS",
        help="delete entries not used for DAYS days (0 = all)",
    )
    parser.add_argument("--dry-run", action="store_true", help="only list what would go")
    args = parser.parse_args(argv)
    if args.older_than is None:
        for folder, age in _entries(args.cache_dir):
            size = sum(p.stat().st_size for p in folder.iterdir() if p.is_file()) / 2**20
            print(f"{folder}  {size:.0f} MB  last used {age / 86400:.1f} days ago")
        return 0
    deleted = prune(args.cache_dir, args.older_than, args.dry_run)
    verb = "would delete" if args.dry_run else "deleted"
    print(f"{verb} {len(deleted)} 2D cache entr{'y' if len(deleted) == 1 else 'ies'}")
    for folder in deleted:
        print(f"  {folder}")
    return 0


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
