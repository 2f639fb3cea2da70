"""Atomic file writes: the one helper every writer of granular uses.

A writer is handed a temporary path next to its target, writes there with
whatever library it uses (h5py, gsd, matplotlib, pandas, plain ``open``), and
on success the temporary replaces the target in one ``rename``; on any error
the target is untouched and the temporary removed.  The guarantees live here:

* the temporary is created exclusively (``O_CREAT | O_EXCL | O_NOFOLLOW``)
  under an unpredictable name, ``.NAME.tmp-<32 random hex digits>``, in the
  target's folder (a planted file or link at a predictable name is never
  opened, written or removed);
* a target that is a symbolic link, or exists and is not a regular file, is
  refused with an error naming it: no link is ever followed, and the file a
  link points to is left alone;
* permissions: an existing target keeps its mode; a new file gets what a
  plain ``open()`` would give it (``0o666`` less the umask, read without
  changing the process's umask), whatever mode the writing library asks for
  (gsd asks for 0640);
* durability: the file is ``fsync``-ed before the rename and the folder
  after it, so a crash leaves either the old or the new file, whole.
"""
from __future__ import annotations

import contextlib
import errno
import os
import secrets
import stat
from pathlib import Path
from typing import Iterator

__all__ = ["UnsafeTargetError", "FileInUseError", "atomic_path", "atomic_write_bytes",
           "atomic_write_text", "check_target", "probe_writable", "locked", "lock_path",
           "same_file", "refuse_same", "TEMP_MARK", "LOCK_SUFFIX"]

#: What every temporary name holds after the target's name (``.NAME.tmp-…``);
#: a cleaner of stale temporaries matches ``.NAME.tmp-*``.
TEMP_MARK = ".tmp-"

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


class UnsafeTargetError(OSError):
    """The target of a write is a symbolic link or not a regular file; the message names it."""


class FileInUseError(OSError):
    """Another process holds the lock of a file granular would write; the message names
    the file and the process."""


def check_target(target: str | Path) -> Path:
    """Refuse a target that cannot be replaced safely; return it as a :class:`~pathlib.Path`.

    Parameters
    ----------
    target : str or pathlib.Path
        The file to be written.

    Returns
    -------
    pathlib.Path
        ``target``.

    Raises
    ------
    UnsafeTargetError
        ``target`` is a symbolic link (even a dangling one), or exists and is
        not a regular file (a folder, a FIFO, a device).
    FileNotFoundError
        The target's folder does not exist.
    """
    path = Path(target)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    if st is not None:
        if stat.S_ISLNK(st.st_mode):
            raise UnsafeTargetError(errno.ELOOP, "is a symbolic link; granular does not write "
                                    "through links (remove it or give the real path)", str(path))
        if not stat.S_ISREG(st.st_mode):
            kind = "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
            raise UnsafeTargetError(errno.EISDIR if stat.S_ISDIR(st.st_mode) else errno.EINVAL,
                                    f"is {kind}", str(path))
    if not folder.is_dir():
        raise FileNotFoundError(errno.ENOENT, f"folder {folder} does not exist", str(path))
    return path


def _create_temporary(path: Path) -> tuple[Path, int]:
    """Create ``.NAME.tmp-<random>`` beside ``path`` exclusively; ``(temp path, fd)``."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC
    for _ in range(100):
        tmp = path.with_name(f".{path.name}{TEMP_MARK}{secrets.token_hex(16)}")
        try:
            return tmp, os.open(tmp, flags, 0o666)  # the kernel applies the umask
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "could not create a unique temporary file", str(path))


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | _CLOEXEC)
    except OSError:
        return  # a platform without directory handles (Windows): nothing to sync
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a folder; the rename is still atomic
    finally:
        os.close(fd)


def probe_writable(target: str | Path) -> Path:
    """Fail early if :func:`atomic_path` could not write ``target``.

    Checks the target (:func:`check_target`), then creates and removes an
    exclusive, unpredictably named temporary in its folder.

    Parameters
    ----------
    target : str or pathlib.Path
        The file to be written later.

    Returns
    -------
    pathlib.Path
        ``target``.

    Raises
    ------
    OSError
        :class:`UnsafeTargetError`, :class:`FileNotFoundError` (no folder), or
        the error of creating a file in the folder (``PermissionError``, …).
    """
    path = check_target(target)
    tmp, fd = _create_temporary(path)
    os.close(fd)
    os.unlink(tmp)
    return path


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """A temporary path that replaces ``target`` atomically when the block succeeds.

    The temporary file exists (empty) when the block starts; the writer may
    open it, truncate it or write it by name.  On leaving the block without
    an exception the temporary gets the mode (see the module docstring), is
    ``fsync``-ed, renamed over ``target``, and the folder is ``fsync``-ed.  On
    an exception the temporary is removed and ``target`` left as it was.

    Parameters
    ----------
    target : str or pathlib.Path
        The file to write; refused if it is a symbolic link or not a regular
        file (:func:`check_target`).

    Yields
    ------
    pathlib.Path
        The temporary path, in the target's folder.

    Examples
    --------
    >>> with atomic_path("run.h5") as tmp:          # doctest: +SKIP
    ...     with h5py.File(tmp, "w") as f:
    ...         f["x"] = 1.0
    """
    path = check_target(target)
    try:
        mode = stat.S_IMODE(os.lstat(path).st_mode)
    except FileNotFoundError:
        mode = None
    tmp, fd = _create_temporary(path)
    try:
        if mode is None:
            mode = stat.S_IMODE(os.fstat(fd).st_mode)  # 0o666 & ~umask, as open() gives
        os.close(fd)
        fd = -1
        yield tmp
        fd = os.open(tmp, os.O_RDONLY | _NOFOLLOW | _CLOEXEC)
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UnsafeTargetError(errno.EINVAL, "the writer left a temporary that is not a "
                                    "regular file", str(tmp))
        os.fchmod(fd, mode)  # also if the writing library recreated the file with its own mode
        os.fsync(fd)
        os.close(fd)
        fd = -1
        check_target(path)  # a link planted at the target while writing is not written through
        os.replace(tmp, path)
        tmp = None
        _fsync_folder(path.parent if str(path.parent) else Path("."))
    finally:
        if fd >= 0:
            os.close(fd)
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


def atomic_write_bytes(target: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``target`` atomically (see :func:`atomic_path`); returns the path."""
    with atomic_path(target) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC | _NOFOLLOW | _CLOEXEC)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
    return Path(target)


def atomic_write_text(target: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``target`` atomically (see :func:`atomic_path`); returns the path."""
    return atomic_write_bytes(target, text.encode(encoding))


# --------------------------------------------------------------------------- outputs vs inputs
def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name the same file: the same inode if both exist, else the same
    resolved path (so ``x.h5`` and ``./d/../x.h5`` and a hard link are the same)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def refuse_same(out: str | Path, *inputs: tuple[str, str | Path | None], option: str = "--out") -> None:
    """Refuse, before any computing, an output that is one of the inputs.

    Parameters
    ----------
    out : path
        The file a command will write.
    inputs : (str, path) pairs
        What each input is ("the spec", "the run file") and its path (``None``: skipped).
    option : str
        How the output was named, for the message.

    Raises
    ------
    UnsafeTargetError
        ``out`` is the same file as an input; the message names both.
    """
    for what, path in inputs:
        if path is not None and same_file(out, path):
            raise UnsafeTargetError(errno.EEXIST, f"{option} is {what} itself ({path}); granular does "
                                    "not write over its own input: give another output file", str(out))


# --------------------------------------------------------------------------- locks
#: The lock file of ``NAME`` is ``.NAME.lock`` in the same folder.
LOCK_SUFFIX = ".lock"

_HELD: dict[tuple, int] = {}   # (lock file, thread) this process holds → nesting depth


def lock_path(target: str | Path) -> Path:
    """The lock file that guards ``target`` (``.NAME.lock`` beside it)."""
    path = Path(target)
    return path.with_name(f".{path.name}{LOCK_SUFFIX}")


@contextlib.contextmanager
def locked(target: str | Path, what: str = "file") -> Iterator[Path]:
    """Hold the advisory lock of ``target`` for the block, or refuse at once.

    A run holds the lock of its run file from start to finish (checkpoints and the
    final write included), ``granular analyze`` while it rewrites the file, a sweep
    point while it runs: a second writer of the same file is refused with
    :class:`FileInUseError` naming the process that holds it, instead of one result
    silently replacing the other.  Readers (export, render, plot) take no lock: every
    write is atomic, so they see the previous or the next complete file.

    The lock is ``fcntl.flock`` on ``.NAME.lock`` (created exclusively of links, removed
    when released; the kernel drops it if the process dies, so a killed run leaves no
    stale lock).  Re-entrant within one process (a sweep point locks, then runs).
    Where ``fcntl`` is missing (Windows) there is no lock.

    Raises
    ------
    FileInUseError
        Another process holds the lock.
    UnsafeTargetError
        The lock file is a link or not a regular file.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - no advisory locks on this platform
        yield Path(target)
        return
    path = Path(target)
    lock = lock_path(path)
    import threading

    # re-entrant per thread: another thread of this process opens its own descriptor, and
    # flock refuses it as it refuses another process
    key = (os.path.join(os.path.realpath(lock.parent if str(lock.parent) else "."), lock.name),
           threading.get_ident())
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield path
        finally:
            _HELD[key] -= 1
        return
    fd = -1
    for _ in range(100):
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | _NOFOLLOW | _CLOEXEC, 0o666)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise UnsafeTargetError(errno.ELOOP, "is a symbolic link (a lock file granular "
                                        "uses); remove it", str(lock)) from None
            if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                # a folder this process cannot create files in: it cannot replace the target
                # either (an atomic write needs a temporary there), so there is nothing to guard
                yield path
                return
            raise
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            os.close(fd)
            raise UnsafeTargetError(errno.EINVAL, "is not a regular file (a lock file granular uses); "
                                    "remove it", str(lock))
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                os.close(fd)
                raise
            try:
                holder = os.read(fd, 64).decode("ascii", "replace").strip()
            except OSError:
                holder = ""
            os.close(fd)
            who = f"process {holder}" if holder.isdigit() else "another process"
            raise FileInUseError(errno.EBUSY, f"is in use: {who} is writing it (lock {lock.name}); "
                                 f"wait for it to finish, or write to another file", str(path)) from None
        try:
            now = os.lstat(lock)
        except FileNotFoundError:
            now = None
        if now is not None and (now.st_ino, now.st_dev) == (st.st_ino, st.st_dev):
            break
        os.close(fd)   # the holder removed the file we opened before we locked it: again
        fd = -1
    else:  # pragma: no cover
        raise FileInUseError(errno.EBUSY, "could not take its lock", str(path))
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        _HELD[key] = 1
        yield path
    finally:
        _HELD.pop(key, None)
        with contextlib.suppress(OSError):
            os.unlink(lock)
        os.close(fd)
