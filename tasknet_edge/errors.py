"""The one exception type that means "the user's input is wrong", and the one place that decides which
other failures are expected.

The CLI turns a :class:`UserError`, and every failure :func:`explain` recognises (a full or read-only
disk, a damaged compressed file, a numeric blow-up), into a single line on stderr and exit code 2.
Anything else is a bug and keeps its traceback.  Torch- and numpy-free: the CLI imports it at start-up.
"""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator

# Exit codes: 2 bad input (one line, nothing written); EXIT_STUCK: the command ran, but a trained point is
# still at chance after its restarts, so its figures are a failure, not a result (one line says what to try);
# EXIT_UNMET: 'tasknet plan' ran, but no candidate meets the constraints (one line names the binding one).
EXIT_BAD_INPUT = 2
EXIT_STUCK = 3
EXIT_UNMET = 4


class UserError(Exception):
    """Bad input from the user: unknown names, wrong shapes, corrupt or missing files, values out of range."""


def choices(name: str, value: object, valid: list[str] | tuple[str, ...]) -> UserError:
    """An error for an unknown name that lists what is valid."""
    return UserError(f"unknown {name} {value!r}; valid: {', '.join(sorted(map(str, valid)))}")


# What the file system can refuse for reasons outside the program: these are the user's to fix.
EXPECTED_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT, errno.EFBIG,
                   errno.ENOTDIR, errno.EISDIR, errno.ENAMETOOLONG, errno.EMFILE, errno.ENFILE, errno.ELOOP,
                   errno.EIO, errno.ENOENT, errno.EEXIST, errno.ENOTEMPTY}


def one_line(text: object, limit: int = 300) -> str:
    """``text`` on one line of at most ``limit`` characters (control characters escaped)."""
    s = " ".join(str(text).split())
    s = "".join(c if c.isprintable() else repr(c)[1:-1] for c in s)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def decode_errors() -> tuple[type[BaseException], ...]:
    """Exceptions of damaged compressed/archived data (zlib, gzip, zip, a file cut short)."""
    import gzip
    import zipfile
    import zlib

    return (zlib.error, gzip.BadGzipFile, zipfile.BadZipFile, EOFError)


def type_name(e: BaseException) -> str:
    """``zlib.error``, ``zipfile.BadZipFile``, ``EOFError``: an exception's type as a reader can look it up."""
    mod = type(e).__module__
    return type(e).__qualname__ if mod == "builtins" else f"{mod}.{type(e).__qualname__}"


def describe_os_error(e: OSError) -> str:
    """'cannot write PATH: No space left on device (ENOSPC)' -- the file and the problem."""
    name = errno.errorcode.get(e.errno or 0, "")
    what = e.strerror or str(e)
    where = f" {e.filename!r}" if e.filename is not None else ""
    where += f" -> {e.filename2!r}" if getattr(e, "filename2", None) is not None else ""
    return one_line(f"file system error on{where}: {what}" + (f" ({name})" if name else ""))


def explain(e: BaseException) -> str | None:
    """One line for an expected failure, or None: an unexpected exception is a bug and keeps its traceback."""
    if isinstance(e, UserError):
        return one_line(e, 1000)
    if isinstance(e, OSError) and e.errno in EXPECTED_ERRNOS:
        return describe_os_error(e)
    if isinstance(e, decode_errors()):
        return one_line(f"damaged compressed data ({type_name(e)}: {e})")
    if isinstance(e, OverflowError):
        return one_line(f"a value is too large for the computation ({e})")
    try:
        import numpy as np  # only when already failing: the CLI's start-up stays numpy-free
    except ImportError:  # pragma: no cover
        return None
    if isinstance(e, np.linalg.LinAlgError):
        return one_line(f"the linear algebra has no solution for these values ({e}); try other values")
    return None


@contextlib.contextmanager
def reading(path: str | os.PathLike, what: str = "file") -> Iterator[None]:
    """Turn the failures of reading a damaged or unreadable ``path`` into one UserError naming it."""
    try:
        yield
    except UserError:
        raise
    except (OSError, *decode_errors()) as e:
        if isinstance(e, OSError) and e.errno is not None and e.errno not in EXPECTED_ERRNOS:
            raise
        problem = e.strerror if isinstance(e, OSError) and e.strerror else f"{type_name(e)}: {e}"
        raise UserError(one_line(f"{what} {os.fspath(path)!r} cannot be read (damaged or truncated): "
                                 f"{problem}")) from None
