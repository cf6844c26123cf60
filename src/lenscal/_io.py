"""Small file helpers shared by every writer: atomic writes and JSON reading with clear errors."""
from __future__ import annotations

import json
import os
import stat
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError


def write_atomic(path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder, then rename.

    A failure leaves no partial file and any existing file at ``path`` untouched.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"output folder '{folder}' does not exist")
    if path.is_dir():
        raise InputError(f"'{path}' is a folder, expected a file to write")
    try:
        _write_replace(path, folder, data)
    except OSError as e:  # named by the file asked for, never by the temporary file beside it
        raise type(e)(e.errno, e.strerror or str(e), str(path)) from None


def _write_replace(path: Path, folder: Path, data) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        if isinstance(data, bytes):
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding="utf-8")
        with f:
            f.write(data)
        # mkstemp makes the file 0600: give it the mode a plain open() would (or the replaced file's)
        os.chmod(tmp, _target_mode(path))
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _target_mode(path: Path) -> int:
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def _reject_constant(name):
    raise ValueError(f"non-standard JSON number {name}")


def read_json(path, what: str, *, nonfinite: bool = False):
    """Parse the JSON file ``path``; ``what`` names it in errors ("observations file").
    ``nonfinite``: NaN/Infinity (not JSON) are read as floats for the caller to refuse by place,
    else they make the file invalid."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{what} '{path}' does not exist") from None
    except IsADirectoryError:
        raise InputError(f"{what} '{path}' is a folder, expected a JSON file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{what} '{path}' cannot be read: {e}") from None
    if not text.strip():
        raise InputError(f"{what} '{path}' is empty")
    try:
        return json.loads(text, parse_constant=float if nonfinite else _reject_constant)
    except (json.JSONDecodeError, ValueError) as e:
        raise InputError(f"{what} '{path}' is not valid JSON ({e})") from None


def dumps(obj) -> str:
    """JSON text with a trailing newline; NaN/inf are refused (they are not JSON)."""
    return json.dumps(obj, indent=1, allow_nan=False) + "\n"


def jsonable(v):
    """``v`` as plain JSON data: numpy arrays and scalars as lists and numbers, non-finite floats as
    None (JSON has no NaN), dict keys as strings."""
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist())
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if np.isfinite(f) else None
    return v
