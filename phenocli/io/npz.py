"""Deterministic, atomic ``.npz`` writing (fixed zip timestamps, so a seed gives the same bytes)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import numpy.typing as npt

from phenocli.errors import InputError
from phenocli.io.atomic import atomic_path

__all__ = ["read_npz", "write_npz"]


def write_npz(path: str | Path, arrays: dict[str, npt.ArrayLike]) -> None:
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def read_npz(path: str | Path, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    p = Path(path)
    if not p.is_file():
        raise InputError("no such file", p)
    try:
        with np.load(p, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise InputError(f"not a readable .npz: {exc}", p) from exc
    missing = [k for k in required if k not in out]
    if missing:
        raise InputError(f"missing arrays {', '.join(missing)}", p)
    return out
