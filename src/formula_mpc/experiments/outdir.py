"""A sweep's output folder: one ``formula reproduce`` at a time, and no stray temporaries.

The lock is an advisory ``flock`` on :data:`LOCK_FILE` in the folder, held for the whole
call. The kernel releases it when its holder dies, however it dies, so a lock file left
by a killed sweep never blocks the next one; a live holder's pid is in the file, for the
message. A call that ends normally removes the file (after checking, on taking the
lock, that the file it locked is still the one in the folder, so that two processes never
both hold a lock on different files). ``flock`` is POSIX, as is the rest of the atomic
writing (:func:`formula_mpc.run_output.write_atomic`).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from formula_mpc.errors import InputError

LOCK_FILE = ".formula-reproduce.lock"
"""Name of the lock file inside a sweep's output folder."""


class FolderInUseError(InputError):
    """Another live process holds the output folder's lock; the message is one line."""


def _holder(fd: int) -> str:
    """The pid recorded in an open lock file, or ``"unknown"``."""
    try:
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        return "unknown"
    return text if text.isdigit() else "unknown"


@contextlib.contextmanager
def locked(folder: str | Path, what: str = "--out") -> Iterator[Path]:
    """Hold ``folder``'s lock for the ``with`` block.

    Args:
        folder: An existing output folder.
        what: The option that named it, for the message.

    Yields:
        The lock file's path.

    Raises:
        FolderInUseError: when another live process holds the lock.
    """
    path = Path(folder) / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid = _holder(fd)
            os.close(fd)
            raise FolderInUseError(
                f"{what}: {folder} is in use by another `formula reproduce` (pid {pid}); "
                "wait for it to finish or choose another folder"
            ) from None
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:  # its holder removed it after we opened it
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        path.unlink(missing_ok=True)  # still held: nobody else can have replaced it
        os.close(fd)


def remove_temporaries(folder: str | Path) -> int:
    """Delete the temporary files a killed atomic write left under ``folder``.

    Only names of :func:`formula_mpc.run_output.write_atomic`'s form (``.NAME.*.tmp``) are
    touched. Call it while holding the folder's lock, when nothing else writes there.

    Returns:
        How many files were removed.
    """
    removed = 0
    for root, _, names in os.walk(folder):
        for name in names:
            if name.startswith(".") and name.endswith(".tmp") and name.count(".") >= 3:
                Path(root, name).unlink(missing_ok=True)
                removed += 1
    return removed
