"""Reading images (the only module besides remap and the commands that touches image files): grey or
colour, 8 or 16 bit, PNG/JPEG/TIFF/BMP/PNM; the image files of folders in natural order; view names."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ._io import write_atomic
from .errors import InputError

__all__ = ["IMAGE_EXTENSIONS", "WRITABLE_EXTENSIONS", "read_image", "read_raw", "to_gray", "image_files", "view_names",
           "output_image_name", "output_image_names", "write_image"]


IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pnm")


def read_image(path, *, dtype: str = "uint8") -> np.ndarray:
    """Read an image file as a 2-D grey image.

    PNG, JPEG, TIFF, BMP and PNM; grey or colour (converted with the usual luma weights), 8 or 16
    bit (or float TIFF). ``dtype="uint8"`` returns uint8 (16-bit images are rounded to 8 bits);
    ``dtype="float"`` returns float32 grey levels on the 0..255 scale, keeping 16-bit precision.
    Raises :class:`InputError` for a missing, empty, or unreadable file.
    """
    if dtype not in ("uint8", "float"):
        raise InputError(f"`dtype` must be 'uint8' or 'float', got {dtype!r}")
    img = read_raw(path)
    try:
        return to_gray(img, dtype, f"image '{path}'")
    except cv2.error as e:
        raise InputError(f"image '{path}' cannot be converted to grey: {str(e).strip().splitlines()[-1]}") from None


def to_gray(img, dtype, what="`image`"):
    img = np.asarray(img)
    if img.ndim == 3:
        ch = img.shape[2]
        if ch == 1:
            img = img[..., 0]
        elif ch in (3, 4):
            if img.dtype not in (np.uint8, np.uint16, np.float32):
                img = img.astype(np.float32)
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if ch == 3 else cv2.COLOR_BGRA2GRAY)
        else:
            raise InputError(f"{what} has {ch} channels; expected 1 (grey), 3 (colour) or 4 (with alpha)")
    if img.ndim != 2:
        raise InputError(f"{what} must be a 2-D grey or 3-D colour array, got shape {img.shape}")
    if img.shape[0] < 8 or img.shape[1] < 8:
        raise InputError(f"{what} is too small ({img.shape[1]}x{img.shape[0]} px)")
    if img.dtype == np.uint8:
        g = img
        scale = 1.0
    elif img.dtype == np.uint16:
        g = img
        scale = 1.0 / 257.0
    elif img.dtype.kind in "iu":
        g = img.astype(np.float64)
        scale = 255.0 / max(float(g.max()), 1.0)
    elif img.dtype.kind == "f":
        g = img.astype(np.float64)
        if not np.all(np.isfinite(g)):
            raise InputError(f"{what} has non-finite pixel values")
        scale = 255.0 if g.max() <= 1.0 else 1.0
    else:
        raise InputError(f"{what} has unsupported pixel type {img.dtype}")
    if dtype == "uint8":
        if g.dtype == np.uint8:
            return g
        return np.clip(np.rint(g.astype(np.float64) * scale), 0, 255).astype(np.uint8)
    return (g.astype(np.float32) * np.float32(scale)) if scale != 1.0 else g.astype(np.float32)


def read_raw(path):
    """The decoded image as stored (for overlays in colour); same checks as :func:`read_image`."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"image '{p}' does not exist")
    if p.is_dir():
        raise InputError(f"image '{p}' is a folder, expected an image file")
    try:
        data = np.fromfile(str(p), dtype=np.uint8)
    except OSError as e:
        raise InputError(f"image '{p}' cannot be read: {e}") from None
    if data.size == 0:
        raise InputError(f"image '{p}' is empty (0 bytes)")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(f"image '{p}' is not a readable image (expected PNG, JPEG, TIFF, BMP or PNM)")
    return img


def _natural_key(path):
    """Sort key: 'img2' before 'img10'."""
    import re
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _view_names(paths):
    names = [p.name for p in paths]
    if len(set(names)) == len(names):
        return names
    return [str(p) for p in paths]


def image_files(paths) -> list:
    """The image files of ``paths`` (files, or folders: their PNG/JPEG/TIFF/BMP/PNM files in natural
    name order, img2 before img10), as Paths in input order; none -> InputError."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files += sorted((f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXTENSIONS and f.is_file()),
                            key=_natural_key)
        else:
            files.append(p)
    if not files:
        raise InputError("no image files given (or the folders hold no PNG/JPEG/TIFF/BMP/PNM images)")
    return files


def view_names(files) -> list:
    """The view names :func:`detect_images` gives ``files``: file names, full paths when names repeat."""
    return _view_names([Path(f) for f in files])


WRITABLE_EXTENSIONS = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")


def output_image_name(path) -> str:
    """The file name an image derived from ``path`` is written under: the same name where OpenCV
    writes its format (``IMG_1.JPG`` stays ``IMG_1.JPG``), else the stem with ``.png``."""
    p = Path(path)
    return p.name if p.suffix.lower() in WRITABLE_EXTENSIONS else p.stem + ".png"


def output_image_names(files) -> list:
    """:func:`output_image_name` of every file; two files that would be written under the same
    name (``a/x.png``, ``b/x.png``) -> InputError naming them, before anything is written."""
    out = [output_image_name(f) for f in files]
    seen = {}
    for f, name in zip(files, out):
        if name in seen:
            raise InputError(f"'{seen[name]}' and '{f}' would both be written as {name}; give images with "
                             f"distinct names")
        seen[name] = f
    return out


def write_image(path, image) -> None:
    """Write ``image`` (grey or BGR, 8 or 16 bit) to ``path`` in the format of its extension,
    atomically (:func:`lenscal._io.write_atomic`)."""
    ext = Path(path).suffix.lower()
    ok, buf = cv2.imencode(ext, image)
    if not ok:
        raise InputError(f"cannot encode the result as {ext}")
    write_atomic(path, buf.tobytes())
