"""What the autopilot does with a state file it cannot use: keep it, under a name nothing writes.

The state directory holds ``params.json`` and ``mission.plan``, each replaced atomically
(temporary file in the same directory, fsync, ``os.replace``). A file that cannot be read back
(truncated by a full disk, edited by hand, garbage) must not be overwritten by the next save:
it is the only copy of the operator's values. :func:`move_aside` renames it to
``<name>.corrupt-<UTC time>`` (``-2``, ``-3``, ... if that name is taken: an existing file is never
replaced), after which the service starts on defaults and the next save writes a fresh file.

:func:`remove_stale_temporaries` deletes what a save interrupted by a crash or power loss leaves
(the temporary file before its rename); it runs at start, before anything is saved.
"""

from __future__ import annotations

import errno
import logging
import os
import time
from pathlib import Path

log = logging.getLogger(__name__)

CORRUPT_TAG = "corrupt"
_MAX_SUFFIX = 1000  # candidates tried per second of clock before giving up


def utc_stamp(unix_s: float) -> str:
    """``20250102T030405Z``: sortable, no characters a file system or shell treats specially."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(unix_s))


def move_aside(path: Path, *, unix_s: float, tag: str = CORRUPT_TAG) -> Path:
    """Rename ``path`` to ``<name>.<tag>-<UTC time>[-N]`` in the same directory and return the new path.

    Never replaces an existing file: the new name is taken with ``os.link`` (which fails if it
    exists), then the old name removed; on a file system without hard links, an existence check
    and ``os.rename`` (the state directory has one writer, the autopilot). OSError if it cannot.
    """
    path = Path(path)
    base = f"{path.name}.{tag}-{utc_stamp(unix_s)}"
    for n in range(1, _MAX_SUFFIX + 1):
        target = path.with_name(base if n == 1 else f"{base}-{n}")
        try:
            os.link(path, target, follow_symlinks=False)
        except FileExistsError:
            continue
        except OSError as exc:
            if isinstance(exc, FileNotFoundError) or not _link_unsupported(exc):
                raise
            if target.exists() or target.is_symlink():
                continue
            os.rename(path, target)
        else:
            os.unlink(path)
        fsync_directory(path.parent)
        return target
    raise FileExistsError(f"{base}: {_MAX_SUFFIX} names taken")


def _link_unsupported(exc: OSError) -> bool:
    # EPERM: Linux for a directory (a params.json that is a directory); the others: FAT, some FUSE.
    return exc.errno in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK, errno.ENOSYS)


def remove_stale_temporaries(directory: Path, pattern: str) -> list[Path]:
    """Delete the files in ``directory`` matching the glob ``pattern``; the ones removed (logged)."""
    removed = []
    try:
        candidates = sorted(Path(directory).glob(pattern))
    except OSError as exc:
        log.warning("cannot list %s for stale temporary files: %s", directory, exc)
        return removed
    for stale in candidates:
        try:
            if stale.is_dir() and not stale.is_symlink():
                continue  # never a save's temporary (mkstemp makes files); not ours to delete
            stale.unlink()
        except OSError as exc:
            log.warning("cannot remove %s (left by an interrupted save): %s", stale, exc)
            continue
        log.warning("removed %s (left by an interrupted save)", stale)
        removed.append(stale)
    return removed


def fsync_directory(path: Path) -> None:
    """Make the rename durable (POSIX: the directory entry is data of the directory)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
