"""Reading user-named input files safely: regular files only, with a cap on size.

Every file granular reads because a user named it (a spec, a sweep spec, a mesh, a run
file, a GSD or XYZ start) passes :func:`check_input` first, or is read whole by
:func:`read_input_bytes`.  A FIFO, a device, a socket or a folder is refused with a
message that says what it is (never "does not exist"), and a file larger than the cap
is refused before it is read, so that no input can hang a command or grow its memory
without bound.
"""
from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

__all__ = ["InputFileError", "check_input", "read_input_bytes", "read_input_text", "MAX_INPUT_BYTES",
           "MAX_SPEC_BYTES", "describe_mode"]

#: Largest input file read whole (a mesh, a GSD or XYZ start): 1 GiB.
MAX_INPUT_BYTES = 1 << 30
#: Largest JSON spec: 16 MiB (a spec is a few kilobytes; a mesh's vertices stored in a
#: spec are a few hundred).
MAX_SPEC_BYTES = 16 << 20

_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)


class InputFileError(OSError):
    """An input file is missing, not a regular file, too large or unreadable; the message
    names it and says which."""

    def __str__(self) -> str:  # "PATH: reason", one line
        return f"{self.filename}: {self.strerror}" if self.filename else str(self.strerror)


def describe_mode(mode: int) -> str:
    """What a ``st_mode`` is, in words ("a folder", "a FIFO (named pipe)", ...)."""
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _refuse(path, what: str, reason: str, code: int = errno.EINVAL) -> InputFileError:
    label = f"{what} {path}" if what else str(path)
    return InputFileError(code, reason, label)


def check_input(path: str | Path, what: str = "", limit: int = MAX_INPUT_BYTES) -> Path:
    """Refuse an input that is not a readable regular file of at most ``limit`` bytes.

    Parameters
    ----------
    path : str or pathlib.Path
        The file (a symbolic link to a regular file is fine).
    what : str
        What the file is ("mesh file", "run file"), for the message.
    limit : int
        Largest size accepted (bytes).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    InputFileError
        Missing ("cannot read: does not exist"), a folder, FIFO, device or socket ("is a FIFO ..."),
        larger than ``limit``, or not readable; the message names the file.
    """
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise _refuse(path, what, "cannot read: does not exist", errno.ENOENT) from None
    except OSError as exc:
        raise _refuse(path, what, f"cannot be read: {exc.strerror}", exc.errno or errno.EIO) from None
    if not stat.S_ISREG(st.st_mode):
        raise _refuse(path, what, f"is {describe_mode(st.st_mode)}, not a regular file")
    if st.st_size > limit:
        raise _refuse(path, what, f"is {st.st_size} bytes, more than the {limit} bytes granular "
                      "reads from such a file", errno.EFBIG)
    if not os.access(path, os.R_OK):
        raise _refuse(path, what, "cannot be read: permission denied", errno.EACCES)
    return path


def read_input_bytes(path: str | Path, what: str = "", limit: int = MAX_INPUT_BYTES) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes (see :func:`check_input`).

    The file is opened without blocking (a FIFO swapped in after the check does not
    hang the read), checked again on the open descriptor, and read up to ``limit + 1``
    bytes, so a file that grows while it is read is refused too.
    """
    path = Path(path)
    check_input(path, what, limit)
    try:
        fd = os.open(path, os.O_RDONLY | _NONBLOCK | _CLOEXEC)
    except OSError as exc:
        raise _refuse(path, what, f"cannot be read: {exc.strerror}", exc.errno or errno.EIO) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise _refuse(path, what, f"is {describe_mode(st.st_mode)}, not a regular file")
        chunks, total = [], 0
        while total <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > limit:
            raise _refuse(path, what, f"is more than the {limit} bytes granular reads from such a file",
                          errno.EFBIG)
        return b"".join(chunks)
    except InputFileError:
        raise
    except OSError as exc:
        raise _refuse(path, what, f"cannot be read: {exc.strerror}", exc.errno or errno.EIO) from None
    finally:
        os.close(fd)


def read_input_text(path: str | Path, what: str = "", limit: int = MAX_INPUT_BYTES) -> str:
    """The UTF-8 text of a regular file (see :func:`read_input_bytes`); a binary file is
    refused with a message naming it and the byte offset."""
    data = read_input_bytes(path, what, limit)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _refuse(path, what, f"is not UTF-8 text (byte {exc.start}: {data[exc.start:exc.start + 1]!r}); "
                      "is it a binary file?") from None
