"""Atomic file and folder writes: a reader sees the old content or the new, never half.

Write to a temporary sibling (same filesystem, so a rename is atomic), fsync it, then rename over
the final name. A crash at any moment leaves the previous content intact and at most a hidden
`.tmp-<name>.<pid>.*` sibling, never a partial file under the final name.

What a crash leaves is named after its owner's PID so the next writer of the same path can prove it
dead and remove it (or, for a folder swapped out by a killed overwrite, put it back) — otherwise
every killed merge would leave a model-sized `.tmp-*` folder forever. Replacing an existing folder
exchanges the two directory entries in one step (Linux `renameat2(RENAME_EXCHANGE)`), so the path
never stops existing; where that call is missing the old folder is moved aside as `.old-<name>.<pid>`
first, and `recover_interrupted` (run by the next write and by dataset opening) restores it if the
process died between the two renames. Temporary files and folders are created private (mkstemp /
mkdtemp), then given the permissions the process umask allows, like any normally created output.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import glob
import logging
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

__all__ = [
    "atomic_dir",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "exchange_paths",
    "make_temp_dir",
    "recover_interrupted",
    "refuse_output_over_inputs",
    "remove_stale_leftovers",
    "swap_into",
]

log = logging.getLogger("chi0.utils.atomic")


def _fsync_dir(path: Path) -> None:
    # The rename itself is durable only once the directory entry is flushed.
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


def current_umask() -> int:
    """The process umask, read without changing it (Linux /proc), else by the set-and-restore dance."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _honour_umask(path: Path, *, is_dir: bool) -> None:
    """mkstemp/mkdtemp create 0600/0700 whatever the umask; give outputs the mode open()/mkdir() would."""
    with contextlib.suppress(OSError):
        os.chmod(path, (0o777 if is_dir else 0o666) & ~current_umask())


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return True  # cannot prove anything about it
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _owner_pid(leftover: Path, prefix: str) -> int | None:
    """The PID in `<prefix><pid>[.<random>]`, None when the name carries none (not ours to judge)."""
    rest = leftover.name[len(prefix):]
    head = rest.split(".", 1)[0]
    return int(head) if head.isdigit() else None


def _dead_leftovers(final: Path, kind: str) -> list[tuple[Path, int]]:
    """(leftover, owner PID) for every `.<kind>-<name>.<pid>*` sibling whose owner is not running."""
    prefix = f".{kind}-{final.name}."
    if not final.parent.is_dir():
        return []
    found = []
    for p in final.parent.glob(f"{glob.escape(prefix)}*"):
        pid = _owner_pid(p, prefix)
        if pid is not None and pid != os.getpid() and not _pid_alive(pid):
            found.append((p, pid))
    return found


def recover_interrupted(path: str | os.PathLike[str]) -> bool:
    """Put back a folder a killed overwrite had moved aside; True if one was restored.

    The fallback swap renames `path` to `.old-<name>.<pid>` and then the new folder to `path`; a kill
    between the two leaves nothing at `path`. If `path` is missing and such a folder exists whose
    owner is dead, the newest one is moved back.
    """
    final = Path(path)
    if final.exists():
        return False
    olds = sorted((p for p, _ in _dead_leftovers(final, "old")), key=lambda p: p.stat().st_mtime)
    if not olds:
        return False
    os.replace(olds[-1], final)
    log.warning("%s: restored from %s (an overwrite was killed mid-swap)", final, olds[-1].name)
    return True


def remove_stale_leftovers(path: str | os.PathLike[str]) -> list[Path]:
    """Delete `.tmp-<name>.<pid>.*` / `.old-<name>.<pid>` siblings of `path` whose process is gone.

    Only leftovers that name a PID which no longer runs are touched, so a concurrent writer's
    temporary folder is never removed. Returns what was removed (each one is logged).
    """
    final = Path(path)
    recover_interrupted(final)
    removed = []
    for p, pid in _dead_leftovers(final, "tmp") + _dead_leftovers(final, "old"):
        size = _tree_size(p)
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
        if not p.exists():
            removed.append(p)
            log.warning("removed %s (%.1f MB) left by a killed run (process %d is gone)", p, size / 1e6, pid)
    return removed


def _tree_size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(root, f)).st_size
    return total


# -- atomic exchange of two paths -----------------------------------------------------------------
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100
_renameat2 = None


def _load_renameat2():
    global _renameat2
    if _renameat2 is None:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            fn = libc.renameat2
            fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
            fn.restype = ctypes.c_int
            _renameat2 = fn
        except (OSError, AttributeError):
            _renameat2 = False
    return _renameat2 or None


def exchange_paths(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """Swap two existing paths in one atomic step (Linux renameat2 RENAME_EXCHANGE).

    Returns False where the kernel, libc or filesystem cannot (the caller then falls back).
    """
    fn = _load_renameat2()
    if fn is None:
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EPERM):
        return False
    raise OSError(err, f"renameat2(RENAME_EXCHANGE) {a} <-> {b}: {os.strerror(err)}")


def swap_into(tmp: Path, final: Path) -> None:
    """Make `tmp` the folder at `final` (an existing `final` is replaced) without `final` ever missing."""
    if not final.exists():
        os.replace(tmp, final)
        return
    if exchange_paths(tmp, final):
        shutil.rmtree(tmp, ignore_errors=True)  # now holds the previous version
        return
    old = final.with_name(f".old-{final.name}.{os.getpid()}")
    os.replace(final, old)
    os.replace(tmp, final)  # a kill before this line: recover_interrupted() puts `old` back
    shutil.rmtree(old, ignore_errors=True)


# -- public writers ---------------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO]:
    """Open a temporary sibling of `path` for writing; on clean exit rename it over `path`.

    On an exception the temporary file is removed and `path` is left untouched.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write supports mode 'w' or 'wb', got {mode!r}")
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".tmp-{final.name}.{os.getpid()}.", dir=final.parent)
    tmp = Path(tmp_name)
    try:
        encoding = None if "b" in mode else "utf-8"
        with os.fdopen(fd, mode, encoding=encoding) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        _honour_umask(tmp, is_dir=False)
        os.replace(tmp, final)
        _fsync_dir(final.parent)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_write(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    with atomic_write(path, "w") as fh:
        fh.write(text)


def make_temp_dir(final: str | os.PathLike[str]) -> Path:
    """A fresh `.tmp-<name>.<pid>.*` sibling folder of `final` (umask-honouring); stale ones of dead
    processes are removed first."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_leftovers(final)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{final.name}.{os.getpid()}.", dir=final.parent))
    _honour_umask(tmp, is_dir=True)
    return tmp


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Build a folder in a temporary sibling and move it to `path` only when complete.

    Yields the temporary folder to fill. If `path` exists it is replaced only when `overwrite` is
    true, and only after the new folder is complete, by an atomic exchange where the OS has one, so
    `path` always holds a complete version. Leftovers of killed earlier runs are cleaned first.
    """
    final = Path(path)
    recover_interrupted(final)
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} already exists (pass overwrite=True to replace it)")
    tmp = make_temp_dir(final)
    try:
        yield tmp
        swap_into(tmp, final)
        _fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def refuse_output_over_inputs(out: str | os.PathLike[str], inputs: Iterable[str | os.PathLike[str]]) -> None:
    """Raise ValueError if `out` is one of `inputs` or contains one (an overwrite would destroy it)."""
    target = Path(out).resolve()
    for item in inputs:
        src = Path(item).resolve()
        if src == target or target in src.parents:
            what = "is" if src == target else "contains"
            raise ValueError(f"output {out} {what} the input {item}; choose another output folder")
