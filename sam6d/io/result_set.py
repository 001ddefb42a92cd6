"""All-or-nothing result folders: a run writes its whole set of files into a staging folder beside
the target and swaps it in at the end, so a reader finds the previous complete set or the new one,
never a mix, whatever stops the run (an error, Ctrl-C, a full disk, a kill).

    with staged_output(out, names) as stage:     # fails at once if ``out`` cannot be written
        ...compute...
        write(stage / "a.json"); write(stage / "b.png")
    # here ``out`` holds the new set; other entries of ``out`` (e.g. a cache/ folder) are kept

The swap is one ``renameat2(RENAME_EXCHANGE)`` of the two folders where the kernel has it (Linux),
else two renames (a moment with no ``out``, never a mixed one). Staging folders of killed runs are
removed by the next run on the same target.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path

from ..errors import InputError

__all__ = ["staged_output", "check_output_dir", "clean_stale_staging"]

_TAG = ".sam6d-"


def check_output_dir(out: str | Path) -> Path:
    """``out`` as an absolute path after checking that it can be a results folder; InputError if not."""
    out = Path(out).absolute()
    if out.is_symlink():  # swap the folder the link points to, keep the link
        out = out.resolve()
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is an existing file, not a folder; pass a folder path")
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"--out {out} is inside {parent}, which is a file; pass a folder path")
    for folder in (out, parent) if out.exists() else (parent,):
        if not os.access(folder, os.W_OK | os.X_OK):
            raise InputError(f"--out folder {folder} is not writable; choose another --out or fix its permissions")
    return out


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale_staging(out: str | Path) -> list[Path]:
    """Remove the staging folders that killed runs on ``out`` left beside it; returns those removed."""
    out = Path(out).absolute()
    removed: list[Path] = []
    if not out.parent.is_dir():
        return removed
    for p in out.parent.glob(f".{out.name}{_TAG}*.tmp"):
        try:
            pid = int(p.name[len(f".{out.name}{_TAG}") :].split("-")[0])
        except ValueError:
            continue
        if pid != os.getpid() and not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: the file system cannot exchange
        return False
    raise OSError(err, os.strerror(err), str(a))


@contextlib.contextmanager
def _no_sigint() -> Iterator[None]:
    """Hold SIGINT back (main thread only) while the swap runs, so Ctrl-C cannot split it."""
    main = threading.current_thread() is threading.main_thread()
    if main and hasattr(signal, "pthread_sigmask"):
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
    else:
        yield


def _commit(stage: Path, out: Path, names: set[str]) -> None:
    """Make ``stage`` the new ``out``: entries of the old ``out`` outside ``names`` move over first."""
    moved: list[str] = []
    if out.is_dir():
        try:
            for entry in os.listdir(out):
                if entry not in names and not (stage / entry).exists():
                    os.rename(out / entry, stage / entry)
                    moved.append(entry)
        except BaseException:
            for entry in moved:  # put the kept entries back before giving up
                os.rename(stage / entry, out / entry)
            raise
        old = out.parent / f".{out.name}{_TAG}{os.getpid()}-old.tmp"
        if _exchange(stage, out):
            shutil.rmtree(stage, ignore_errors=True)  # now holds the previous set
            return
        os.rename(out, old)
        os.rename(stage, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(stage, out)


@contextlib.contextmanager
def staged_output(out: str | Path, names: Iterable[str]) -> Iterator[Path]:
    """A fresh staging folder beside ``out`` for the result files ``names``; swapped in on success,
    removed on any exception (``out`` then keeps its previous complete set). The folder is created
    on entry, so an unwritable ``out`` fails before any work."""
    out = check_output_dir(out)
    clean_stale_staging(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        stage = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}{_TAG}{os.getpid()}-", suffix=".tmp"))
    except OSError as exc:
        raise InputError(f"cannot write to --out {out} ({exc.strerror}); choose another --out") from None
    try:
        yield stage
        with _no_sigint():
            _commit(stage, out, set(names))
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
