"""One run per folder: an advisory lock on the run folder, held while the run lives.

Two processes started on the same ``hydra.run.dir`` would both write ``metrics.csv`` and
``checkpoint.pt`` and both end "complete", each file standing on the other's rows. The
training app takes an exclusive ``flock`` on the folder itself (its directory's file
descriptor) before it writes anything there, and keeps it until the process ends; a
second process is refused with one line naming the holder, which the holder writes to
``run.lock`` once it has the lock. The kernel drops the lock with its process, so the
lock, not the file's presence, decides: a run killed by SIGKILL leaves a stale
``run.lock`` and no obstacle. The standard library's ``fcntl`` does it; where it is
missing (Windows) no lock is taken.
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = ["HOLDER_FILE", "RunFolderBusy", "lock_run_folder"]

HOLDER_FILE = "run.lock"
# the folders this process holds: their descriptors stay open (and locked) until it ends
_held: dict[str, int] = {}


class RunFolderBusy(RuntimeError):
    """Another live process holds the run folder."""


def lock_run_folder(run_dir) -> None:
    """Take the run folder's lock for the rest of this process, or raise
    :class:`RunFolderBusy` naming its holder. Taking it again in the same process (a
    second job of a sequential multirun in the same folder) is a no-op."""
    path = Path(run_dir).resolve()
    if fcntl is None or str(path) in _held:
        return
    path.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        try:
            holder = (path / HOLDER_FILE).read_text().strip() or "another process"
        except OSError:
            holder = "another process"
        raise RunFolderBusy(
            f"the run folder {path} is in use by {holder}: one run per folder; wait for it "
            f"to end or choose another hydra.run.dir."
        ) from None
    _held[str(path)] = fd
    stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime())
    tmp = path / f"{HOLDER_FILE}.tmp"
    tmp.write_text(f"pid {os.getpid()} on {socket.gethostname()} since {stamp}\n")
    os.replace(tmp, path / HOLDER_FILE)
