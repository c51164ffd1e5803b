"""Temp files for atomic writes (checkpoints, cached clips): their name, mode and orphans.

A write goes to `.<target name>.<pid>.<8 random chars><suffix>` next to the
target, then `os.replace`s it. The temp file gets the mode a plain `open()`
would give (`0o666 & ~umask`, 0644 on the usual 022 umask), not mkstemp's
0600. A write killed mid-way leaves its temp file behind; the next write of the
same target removes such orphans: temp files of that target whose writer pid is
no longer running on this machine (or that are older than `ORPHAN_AGE_S`, for
a writer on another host), and files of the older naming without a pid
(`LEGACY_PATTERNS`) once they are `LEGACY_AGE_S` old. Nothing else is touched.
"""
from __future__ import annotations

import os
import re
import tempfile
import time
from pathlib import Path

ORPHAN_AGE_S = 24 * 3600  # no write takes a day: older temp files are orphans whatever their pid
LEGACY_AGE_S = 3600  # temp files of the naming before pids (no owner to check): orphans after an hour
_RAND = r"[a-z0-9_]{8}"  # tempfile's random part


def file_mode() -> int:
    """The mode a new file gets from `open()` under the current umask."""
    umask = None
    try:
        with open("/proc/self/status") as f:  # read without changing it (os.umask is process-wide)
            for line in f:
                if line.startswith("Umask:"):
                    umask = int(line.split()[1], 8)
                    break
    except OSError:
        pass
    if umask is None:
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True  # our own: a write in progress in another thread
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):  # PermissionError: it exists (another user's); anything else: keep the file
        return True
    return True


def clean_orphans(target: Path, suffix: str, legacy: tuple[str, ...] = ()) -> list[Path]:
    """Remove orphaned temp files of `target` (see the module docstring); returns the ones removed.

    `legacy`: regexes (full match on the file name) of the older naming.
    """
    target = Path(target)
    own = re.compile(rf"\.{re.escape(target.name)}\.(\d+)\.{_RAND}{re.escape(suffix)}")
    olds = [re.compile(p) for p in legacy]
    removed = []
    now = time.time()
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return removed
    for e in entries:
        m = own.fullmatch(e.name)
        is_legacy = m is None and any(p.fullmatch(e.name) for p in olds)
        if m is None and not is_legacy:
            continue
        try:
            if not e.is_file(follow_symlinks=False):
                continue
            age = now - e.stat(follow_symlinks=False).st_mtime
            if is_legacy:
                stale = age > LEGACY_AGE_S
            else:
                stale = age > ORPHAN_AGE_S or not _pid_alive(int(m.group(1)))
            if stale:
                os.unlink(e.path)
                removed.append(Path(e.path))
        except OSError:
            pass  # gone already, or not ours to remove
    return removed


def make_temp(target: Path, suffix: str = ".tmp", legacy: tuple[str, ...] = ()) -> tuple[int, str]:
    """`(fd, path)` of a new temp file next to `target`, with `file_mode()`; orphans of `target` removed first."""
    target = Path(target)
    clean_orphans(target, suffix, legacy)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.{os.getpid()}.", suffix=suffix)
    try:
        os.fchmod(fd, file_mode())
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    return fd, tmp


def atomic_write_text(target: Path, text: str) -> None:
    """Write `text` to `target` through a temp file and `os.replace`: readers see the old file or the new one."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = make_temp(target, ".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
