"""Writing a file so that no reader ever sees half of it, and telling whether a file changed: the lowest layer,
used by the data index, the caches and the run artifacts alike."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def umask() -> int:
    """The process's umask (read by setting it: a file another thread makes meanwhile is private, not open)."""
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def write_atomic(path: Path, data: bytes | str) -> None:
    """Replace `path` with `data` atomically: a crash leaves the old file or the new one, never a mix, and
    never a stray temporary file. The file is readable as any new file is (0o666 less the umask: 0644 for
    the usual 022), not mkstemp's owner-only 0600."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
            os.fchmod(f.fileno(), 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def file_id(path: Path) -> tuple[int, ...] | None:
    """Which file is at `path`, as it is now: its device, inode, size and mtime, which a write or a replacement
    changes (None: none)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns
