"""Crash-safe file primitives shared by checkpoints, the 2D cache and run folders.

* ``atomic_write``: write to a temporary file in the destination's folder, fsync, then
  ``os.replace`` it over the destination; a crash (or SIGKILL) at any point leaves the previous
  file intact. Temporary files are ``.<name>.tmp-<pid>-<random>``: removed on any Python-level
  failure, and ``remove_stale_temps`` deletes those of dead processes left by a SIGKILL.
* ``file_lock``: an exclusive ``fcntl.flock`` on a lock file, waited for up to a timeout. The
  kernel releases it when its holder dies, so a crashed job never leaves a stale lock (on local
  disks and NFSv4; not on file systems without flock support).
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import secrets
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger("buol")


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (one owned by another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on a directory; the rename is still atomic
        pass
    finally:
        os.close(fd)


def remove_stale_temps(folder: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Delete ``.<name>.tmp-<pid>-*`` files (any name when None) of processes no longer alive
    in ``folder``; returns what was deleted. Files of live processes are left alone."""
    removed = []
    for path in Path(folder).glob(f".{name or '*'}.tmp-*-*"):
        pid = path.name.rsplit(".tmp-", 1)[1].partition("-")[0]
        if pid.isdigit() and not pid_alive(int(pid)):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` to fill a temporary file next to ``path``, then publish it as ``path``.

    The temporary file is fsynced before the rename and the folder after it, so after a power
    loss ``path`` holds either the old or the new content, never a truncated one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path.parent, path.name)
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


class LockTimeout(TimeoutError):
    """A lock was held by another process for longer than the caller was willing to wait."""


@contextmanager
def file_lock(path: str | os.PathLike, timeout: float, what: str = "") -> Iterator[Path]:
    """Hold an exclusive lock on ``path`` (created if needed) for the ``with`` block.

    Args:
        path: the lock file; it records the holder's host and pid (for messages only).
        timeout: seconds to wait for another holder; 0 = fail at once.
        what: what the lock protects, for the waiting / timeout messages.

    Raises:
        LockTimeout: still held by another process after ``timeout`` seconds; the message names
            the lock file and its holder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = open(path, "a+")  # noqa: SIM115 - closed in the finally below
    try:
        start, warned = time.monotonic(), False
        while True:
            try:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as err:
                if err.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
            holder = path.read_text().strip() or "another process"
            waited = time.monotonic() - start
            if waited >= timeout:
                raise LockTimeout(
                    f"{path}: {what or 'this lock'} is held by {holder}; gave up after "
                    f"{waited:.0f} s (wait for that run to finish, or stop it)"
                )
            if not warned:
                log.info("waiting for %s: %s holds %s", what or path, holder, path)
                warned = True
            time.sleep(min(0.5, max(timeout - waited, 0.01)))
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        handle.flush()
        yield path
    finally:
        handle.close()  # releases the flock
