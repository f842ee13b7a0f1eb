"""Records which process opens or renames which file (tests/test_ddp.py, tests/test_launcher.py).

Put this folder on PYTHONPATH and set BUOL_IO_TRACE to a folder: every Python process started
with that environment (DDP ranks, launcher jobs, their loader workers) appends
``<local rank>\\t<read|write|rename>\\t<path>`` lines to ``<BUOL_IO_TRACE>/<pid>.tsv`` for the
paths under BUOL_IO_TRACE_ROOT, through a Python audit hook: the code under test is unchanged.
"""

import os
import sys

_FOLDER = os.environ.get("BUOL_IO_TRACE")
_ROOT = os.environ.get("BUOL_IO_TRACE_ROOT", "/")
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT
_fd = None


def _hook(event: str, args: tuple) -> None:
    global _fd
    if event not in ("open", "os.rename"):
        return
    try:
        if event == "open":
            path, mode, flags = args
            kind = "read"
            if (isinstance(mode, str) and set(mode) & set("wax+")) or (flags or 0) & _WRITE_FLAGS:
                kind = "write"
        else:
            path, kind = args[1], "rename"
        if isinstance(path, int):
            return
        path = os.path.abspath(os.fsdecode(os.fspath(path)))
        if not path.startswith(_ROOT) or path.startswith(_FOLDER):
            return
        if _fd is None:  # os.open of our own file is audited too: opened before it counts
            name = os.path.join(_FOLDER, f"{os.getpid()}.tsv")
            _fd = -1
            _fd = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        if _fd >= 0:
            rank = os.environ.get("LOCAL_RANK", "0")
            os.write(_fd, f"{rank}\t{kind}\t{path}\n".encode())
    except Exception:  # noqa: BLE001 - observing must never change the program's behaviour
        pass


if _FOLDER:
    os.makedirs(_FOLDER, exist_ok=True)
    sys.addaudithook(_hook)
