"""Reading files a user hands over -- recipes, images, input arrays -- as bounded data.

Regular files only (a FIFO or a device named ``x.png`` would block or never end), sizes checked before
reading, an image's size read from its header and checked against a pixel budget before it is decoded,
and pixel values converted by what they mean: 16-bit images scaled from 0..65535 (not clipped at 255),
palette images through their palette (not their indices).  numpy-only (Pillow when images are read), so
the robot uses it too.  Every problem is one :class:`UserError` naming the file.
"""

from __future__ import annotations

import os
import stat
import warnings
from pathlib import Path
from typing import IO

import numpy as np

from tasknet_edge.errors import UserError, one_line

MAX_IMAGE_PIXELS = 1 << 24  # 16.8 Mpx (4096 x 4096): well above a robot camera frame or a task net's input
SIXTEEN_BIT = ("I;16", "I;16L", "I;16B", "I;16N")


def open_regular(path: str | os.PathLike, what: str) -> IO[bytes]:
    """``path`` opened for reading, refused unless it is a regular file (opened without blocking, so a FIFO
    is refused instead of waiting for a writer)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise UserError(f"{what} {os.fspath(path)!r} does not exist") from None
    except OSError as e:
        raise UserError(one_line(f"{what} {os.fspath(path)!r} cannot be opened: {e.strerror or e}")) from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = "a FIFO" if stat.S_ISFIFO(mode) else "a directory" if stat.S_ISDIR(mode) else \
            "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "special"
        raise UserError(f"{what} {os.fspath(path)!r} is {kind}, not a regular file")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def read_regular(path: str | os.PathLike, limit: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes."""
    with open_regular(path, what) as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise UserError(f"{what} {os.fspath(path)!r} is larger than {limit:,} bytes")
    return data


def is_hidden(path: Path, root: Path) -> bool:
    """A dotfile or a file in a dot folder below ``root`` (macOS ``._x.png``, ``.DS_Store``, ``.git``)."""
    return any(part.startswith(".") for part in path.relative_to(root).parts)


def read_image(path: Path, channels: int | None = None, size: tuple[int, int] | None = None,
               max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """One image as (H, W) or (H, W, C): uint8 for 8-bit images, float32 in [0, 1] for 16-bit ones.

    ``channels`` 1 or 3 converts (palette through its colours, grey to RGB); None keeps grey grey and turns
    the rest to RGB.  ``size`` (width, height), when given, and ``max_pixels`` are checked on the header,
    before any pixel is decoded."""
    from PIL import Image, UnidentifiedImageError

    what = f"image {str(path)!r}"
    with open_regular(path, "image") as f, warnings.catch_warnings():
        # Pillow warns from 89 Mpx on and refuses from 179 Mpx on; the checks below decide (and say) first
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(f) as im:
                w, h = im.size
                if size is not None and (w, h) != tuple(size):
                    raise UserError(f"{what} is {w}x{h}; the recipe declares {size[0]}x{size[1]}")
                if w * h > max_pixels:
                    raise UserError(f"{what} is {w}x{h} = {w * h:,} pixels; at most {max_pixels:,} are read")
                return _pixels(im, channels, what)
        except UserError:
            raise
        except Image.DecompressionBombError as e:
            raise UserError(one_line(f"{what} is too large to decode ({e})")) from None
        except (UnidentifiedImageError, OSError, ValueError, SyntaxError, EOFError) as e:
            raise UserError(one_line(f"{what} cannot be read: {type(e).__name__}: {e}")) from None


def _pixels(im, channels: int | None, what: str) -> np.ndarray:
    if im.mode in SIXTEEN_BIT or im.mode == "I":
        a = np.asarray(im)
        if im.mode == "I" and (a.min() < 0 or a.max() > 65535):
            raise UserError(f"{what} holds 32-bit values outside 0..65535; give 8- or 16-bit images")
        a = a.astype(np.float32) / np.float32(65535.0)
        return np.repeat(a[..., None], 3, axis=2) if channels == 3 else a
    if im.mode == "F":
        raise UserError(f"{what} holds floating-point pixels (mode F) of no stated range; give 8- or 16-bit images")
    if im.mode in ("P", "PA"):
        im = im.convert("RGBA")  # through the palette: the indices themselves mean nothing
    grey = im.mode in ("1", "L", "LA")
    target = {1: "L", 3: "RGB"}.get(channels or 0, "L" if grey else "RGB")
    return np.asarray(im.convert(target))


def scale_pixels(a: np.ndarray) -> np.ndarray:
    """An image from :func:`read_image` as float32 in [0, 1]."""
    return a.astype(np.float32) / np.float32(255.0) if a.dtype == np.uint8 else a.astype(np.float32)


def check_input_values(x: np.ndarray, what: str) -> None:
    """Robot inputs are raw uint8 pixels or finite floats: other integers would be taken as floats."""
    if x.dtype == np.uint8:
        return
    if x.dtype == np.bool_ or not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise UserError(f"{what} holds {x.dtype} values; give uint8 pixels (0..255) or floats in [0, 1]")
    if np.issubdtype(x.dtype, np.integer):
        raise UserError(f"{what} holds {x.dtype} values; give uint8 pixels (0..255) or floats in [0, 1] (scale "
                        f"other integers yourself)")
    bad = ~np.isfinite(x)
    if bad.any():
        raise UserError(f"{what} holds {int(bad.sum())} NaN or infinite values (first at input "
                        f"{int(np.argwhere(bad)[0][0])})")


def check_input_range(x: np.ndarray, covered: tuple[float, float] | None, what: str) -> None:
    """Float inputs on the scale the robot model was calibrated for: values far outside the range its int8
    input represents (0..255 floats for a [0, 1] model) would all be clipped to its ends."""
    if covered is None or x.dtype == np.uint8 or not len(x):
        return
    low, high = covered
    slack = 0.5 * (high - low)  # data a little beyond the calibration set is clipped, as it would be on a robot
    lo, hi = float(x.min()), float(x.max())
    if lo < low - slack or hi > high + slack:
        raise UserError(f"{what} holds values in [{lo:g}, {hi:g}]; the robot model's input covers [{low:g}, "
                        f"{high:g}] (float pixels in [0, 1] for images; uint8 arrays may hold 0..255)")


MAX_ARRAY_BYTES = 4 << 30  # one array of an .npz: beyond this it is not inputs for a task network


def check_npz(f: IO[bytes], what: str, limit: int = MAX_ARRAY_BYTES) -> None:
    """Every array of an open .npz within ``limit`` bytes, read from its header (numpy allocates what a
    header claims before reading a byte of a deflated member that may be tiny)."""
    import zipfile

    try:
        with zipfile.ZipFile(f) as z:
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with z.open(info) as m:
                    fmt = np.lib.format
                    version = fmt.read_magic(m)
                    reader = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}.get(version)
                    if reader is None:
                        raise ValueError(f"array format {version} of {info.filename!r}")
                    shape, _, dtype = reader(m)
                n = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
                if n > limit:
                    raise UserError(f"{what}: array {info.filename[:-4]!r} claims shape {shape} ({n:,} bytes); at "
                                    f"most {limit:,} bytes per array are read")
    except UserError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise UserError(one_line(f"{what} is not a readable .npz ({type(e).__name__}: {e})")) from None
    finally:
        f.seek(0)
