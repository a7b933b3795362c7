"""Versioned `.npz` model files without pickle, written byte-for-byte reproducibly.

np.savez stamps each member with the current time; here every member gets a fixed timestamp
so that rebuilding a model from the same inputs gives the same bytes (checked by a test).
Every file carries `format` and `version` members; `load_npz` checks them.
"""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path

import numpy as np

from edgemocap.errors import BadFileError

_FIXED_TIME = (2020, 1, 1, 0, 0, 0)


def save_npz(path, format_name: str, version: int, arrays: dict[str, np.ndarray],
             compress: bool = True) -> None:
    """Write arrays (no object dtypes) plus format/version members, atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    members = {"format": np.array(format_name), "version": np.array(version, dtype=np.int32)}
    members.update(arrays)
    mode = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(tmp, "w", compression=mode) as zf:
        for name in sorted(members):
            array = np.asarray(members[name])
            if array.dtype == object:
                raise TypeError(f"{name}: object arrays need pickle; use fixed-width strings")
            buffer = io.BytesIO()
            if not array.flags.c_contiguous:
                array = np.ascontiguousarray(array)
            np.lib.format.write_array(buffer, array, allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=_FIXED_TIME)
            info.compress_type = mode
            info.external_attr = 0o644 << 16
            zf.writestr(info, buffer.getvalue())
    os.replace(tmp, path)


def load_npz(path, format_name: str, versions: tuple[int, ...],
             required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Load and check a model file. Raises BadFileError naming the file on any mismatch."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise BadFileError(f"{path}: file not found") from None
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise BadFileError(f"{path}: not a readable .npz model file ({exc})") from None
    found = str(arrays.get("format", ""))
    if found != format_name:
        raise BadFileError(f"{path}: expected a {format_name!r} file, found {found or 'none'!r}")
    version = int(arrays.get("version", -1))
    if version not in versions:
        raise BadFileError(f"{path}: {format_name} version {version} is not supported "
                           f"(this edgemocap reads {', '.join(map(str, versions))})")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise BadFileError(f"{path}: missing members {', '.join(missing)}")
    return arrays
