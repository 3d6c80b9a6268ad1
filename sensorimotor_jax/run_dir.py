"""One run per run dir: an advisory lock held for the life of the process.

The lock is ``run.lock`` in the run dir, locked with ``flock``: the kernel releases it
when its process ends, however it ends, so a killed run never leaves a lock that blocks
the next one. The file holds the owner's pid, host and start time, for the message a
second run gets, and is deleted when its run finishes. A lock file found unlocked is a
run that was killed: its checkpoint, if any, is resumed.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path

__all__ = ["LOCK_NAME", "RunDirBusy", "RunDirLock"]

LOCK_NAME = "run.lock"


class RunDirBusy(ValueError):
    """Another live process holds the run dir."""


class RunDirLock:
    """An exclusive lock on a run dir.

    Args:
      run_dir: the directory (created if needed).
      name: the lock file's name in it.
      what, hint: how the message of :class:`RunDirBusy` names the directory, and what it
        suggests.

    Raises (from :meth:`acquire`):
      RunDirBusy: another process holds it (or another lock of this process); the message
        names that process.
      OSError: the directory cannot be created or written.
    """

    def __init__(self, run_dir: str | os.PathLike, *, name: str = LOCK_NAME, what: str = "run dir",
                 hint: str = "Wait for it to finish, or use another run dir."):
        self.path = Path(run_dir) / name
        self.what, self.hint = what, hint
        self._fd: int | None = None
        self._shared = False
        self.stale: dict | None = None  # the owner of a lock left by a killed run, if one was found

    def describe_stale(self) -> str | None:
        """A line about the killed run whose lock this one found, or None."""
        if not self.stale:
            return None
        o = self.stale
        return (f"run dir {self.path.parent}: the previous run (pid {o.get('pid')} on {o.get('host')}, started "
                f"{o.get('started')}) ended without finishing; resuming from its checkpoint if it left one")

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunDirLock:
        if self._fd is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = _read_owner(fd)
                os.close(fd)
                who = f"pid {owner.get('pid', '?')} on {owner.get('host', '?')}, started {owner.get('started', '?')}"
                raise RunDirBusy(f"{self.what} {self.path.parent} is in use by another run ({who}). {self.hint}"
                                 ) from None
            # The file may have been deleted (its run finished) between our open and flock: retry then.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        self.stale = _read_owner(fd) or None
        record = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                             "started": time.strftime("%Y-%m-%d %H:%M:%S")}).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, record, 0)
        self._fd = fd
        return self

    def share(self) -> None:
        """Keep a shared lock only: no new exclusive lock can be taken until :meth:`release`
        (e.g. while a finished run's result still reads the directory)."""
        if self._fd is not None and not self._shared:
            fcntl.flock(self._fd, fcntl.LOCK_SH)
            self._shared = True

    def release(self) -> None:
        """Delete the lock file and unlock (the run finished)."""
        if self._fd is None:
            return
        try:
            if self._shared:  # delete the file only if no one else waits on it (exclusive again)
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            self.path.unlink(missing_ok=True)
        except OSError:
            pass
        os.close(self._fd)
        self._fd = None
        self._shared = False

    def __enter__(self) -> RunDirLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_owner(fd: int) -> dict:
    try:
        data = os.pread(fd, 4096, 0)
        owner = json.loads(data.decode()) if data else {}
        return owner if isinstance(owner, dict) else {}
    except (OSError, ValueError):
        return {}
