"""One writer per output: an exclusive ``fcntl`` lock on a dataset or run directory.

Every command that writes a directory (collect, import-mcap, pretrain, finetune, evaluate)
holds :func:`output_lock` on it for as long as it writes. The lock is a POSIX record lock
(``fcntl.lockf``) on ``.NAME.craft-lock`` beside the directory ``NAME``:

- the kernel drops it when its process ends, however it ends (kill -9 included), so a lock
  never outlives its writer and ``--resume`` after a kill just works;
- POSIX locks are not inherited by forked children, so a worker process left running by a
  killed writer holds nothing;
- it sits beside the directory, not in it, because collect builds its output elsewhere and
  renames it into place, and a dataset's own files stay exactly lerobot's.

The file holds the writer's pid and command line, for the refusal to name it. A clean exit
removes the file; after a kill it stays, unlocked, and the next writer takes it over. Taking
the lock also creates the directories above OUT, so a place where OUT cannot be created is
refused here, before anything is written (and directories created for a run that then fails
before writing are removed again).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

LOCK_SUFFIX = ".craft-lock"


def lock_path(out: Path) -> Path:
    """The lock file of output directory ``out``; its parent resolved, so that two spellings
    of one place (relative, through a symlink) share one lock."""
    out = Path(out).expanduser().absolute()
    return out.parent.resolve() / f".{out.name}{LOCK_SUFFIX}"


def _holder(path: Path) -> str:
    """Who holds the lock at ``path``, as its file says (written right after locking, so a
    reader may briefly find it empty)."""
    for _ in range(20):
        with contextlib.suppress(OSError):
            text = path.read_text().strip()
            if text:
                return text
        time.sleep(0.05)
    return "pid unknown"


def _cannot_create(out: Path, err: OSError, where: Path | None = None) -> ValueError:
    where = where or err.filename or out
    reason = err.strerror or str(err)
    if err.errno == errno.ENOTDIR:
        reason = "a file is in the way (not a directory)"
    elif err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        reason = f"a read-only place ({reason.lower()})"
    return ValueError(f"cannot create {out}: {where}: {reason}")


def _make_parents(out: Path) -> list[Path]:
    """Create the directories above ``out``; return those this call created, deepest last."""
    missing = []
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        missing.append(parent)
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise ValueError(f"cannot create {out}: {parent}: a file is in the way (not a "
                         "directory)")
    created = []
    for directory in reversed(missing):
        try:
            directory.mkdir()
        except FileExistsError:
            continue  # made meanwhile by someone else: theirs, not ours to remove
        except OSError as err:
            _remove_empty(created)
            raise _cannot_create(out, err) from None
        created.append(directory)
    return created


def _remove_empty(directories: list[Path]) -> None:
    for directory in reversed(directories):
        with contextlib.suppress(OSError):  # not empty: something was written there
            directory.rmdir()


def _acquire(path: Path, out: Path) -> int:
    """The locked file descriptor of ``path``; a ValueError naming the holder if held."""
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as err:  # the lock file goes where OUT goes: name that directory
            raise _cannot_create(out, err, path.parent) from None
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno not in (errno.EACCES, errno.EAGAIN):
                raise
            raise ValueError(f"{out} is being written by another process ({_holder(path)}); "
                             "wait for it to finish, or stop it first") from None
        # the holder before us may have removed the file between our open and our lock: then
        # we hold a lock on a file nobody else will open, and must lock the path's new file
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)


@contextlib.contextmanager
def output_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock on output directory ``out`` for the ``with`` block.

    Raises a ValueError (one line) when another process holds it, naming that process, or when
    ``out`` cannot be created there (a file in the way, a read-only place).
    """
    out = Path(out).expanduser()
    absolute = out.absolute()
    if absolute.exists() and not absolute.is_dir():
        raise ValueError(f"{out} exists and is not a directory")
    created = _make_parents(absolute)
    path = lock_path(absolute)
    try:
        fd = _acquire(path, out)
    except BaseException:
        _remove_empty(created)
        raise
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}: {' '.join(_command())}\n".encode())
        yield out
    finally:
        # removed while still locked: a writer waiting on this file then sees another inode
        with contextlib.suppress(OSError):
            os.unlink(path)
        os.close(fd)
        if not absolute.exists():
            _remove_empty(created)


def locks_output[**P, R](pipeline: Callable[P, R]) -> Callable[P, R]:
    """Run ``pipeline(config, ...)`` holding :func:`output_lock` on ``config.out``.

    Under torchrun only rank 0 writes the run directory, so only rank 0 takes the lock (the
    other ranks would otherwise be refused by their own rank 0).
    """

    @functools.wraps(pipeline)
    def locked(*args: P.args, **kwargs: P.kwargs) -> R:
        config = args[0] if args else kwargs["config"]
        if int(os.environ.get("RANK", "0") or 0) != 0:
            return pipeline(*args, **kwargs)
        with output_lock(config.out):
            return pipeline(*args, **kwargs)

    return locked


def _command() -> list[str]:
    """This process's command line as a user typed it (``craft collect ...``)."""
    argv = list(sys.argv)
    if argv and Path(argv[0]).name in ("main.py", "craft", "__main__.py"):
        argv[0] = "craft"
    return argv
