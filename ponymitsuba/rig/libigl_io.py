"""Readers for the libigl rig files: ASCII DMAT, TMAT (stacked 4x3 transforms), TGF, OBJ vertices.

Used for the wolf rig ground truth (``shared/data/wolf_rig``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ponymitsuba.errors import InputError


def _read_text(path: str | os.PathLike) -> str:
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path) from None


def read_dmat(path: str | os.PathLike) -> np.ndarray:
    """libigl ASCII DMAT -> (rows, cols) float64.

    The header line is ``cols rows`` and the values follow in column-major
    order (all of column 0 first). The wolf's 21 x 5075 file gives W (5075, 21).
    """
    tokens = _read_text(path).split()
    if len(tokens) < 2:
        raise InputError("empty DMAT file (no 'cols rows' header)", path)
    try:
        cols, rows = int(tokens[0]), int(tokens[1])
    except ValueError:
        raise InputError(f"DMAT header must be two integers 'cols rows', got {tokens[:2]}", path) from None
    if cols == 0 and rows == 0:
        raise InputError("binary DMAT files are not supported (header '0 0'); save it as ASCII", path)
    values = np.asarray(tokens[2:], dtype=np.float64)
    if values.size != rows * cols:
        raise InputError(f"DMAT header says {cols} x {rows} = {rows * cols} values, file has {values.size}", path)
    return values.reshape(cols, rows).T.copy()


def read_tmat(path: str | os.PathLike) -> np.ndarray:
    """libigl TMAT: B stacked 4x3 affine blocks -> (B, 4, 3) with posed = [v 1] @ T_b (row vectors)."""
    rows = [line.split() for line in _read_text(path).splitlines() if line.strip()]
    if not rows or any(len(r) != 3 for r in rows):
        raise InputError("a TMAT file must have rows of 3 numbers", path)
    if len(rows) % 4:
        raise InputError(f"a TMAT file must have 4 rows per bone, got {len(rows)} rows", path)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4, 3)


def tmat_to_matrices(blocks: np.ndarray) -> np.ndarray:
    """(B, 4, 3) row-vector blocks -> (B, 4, 4) column-vector transforms M_b = [T_b^T; 0 0 0 1]."""
    blocks = np.asarray(blocks, dtype=np.float64)
    out = np.zeros(blocks.shape[:-2] + (4, 4))
    out[..., :3, :] = np.swapaxes(blocks, -1, -2)
    out[..., 3, 3] = 1.0
    return out


def read_tgf(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """libigl TGF -> (joints (J, 3), bones (B, 2) zero-based joint pairs).

    Joint lines ``index x y z``, a ``#`` line, bone lines ``a b [...]``
    (one-based), an optional ``#`` and further sections (ignored).
    """
    joints, bones, section = [], [], 0
    for n, line in enumerate(_read_text(path).splitlines(), 1):
        s = line.split()
        if not s:
            continue
        if s[0].startswith("#"):
            section += 1
            if section >= 2:
                break
            continue
        try:
            if section == 0:
                joints.append([float(x) for x in s[1:4]])
                if len(joints[-1]) != 3:
                    raise ValueError
            else:
                bones.append([int(s[0]) - 1, int(s[1]) - 1])
        except (ValueError, IndexError):
            raise InputError(f"line {n}: cannot parse {line.strip()!r}", path) from None
    j, b = np.asarray(joints, dtype=np.float64).reshape(-1, 3), np.asarray(bones, dtype=np.int64).reshape(-1, 2)
    if b.size and (b.min() < 0 or b.max() >= len(j)):
        raise InputError(f"bone joint index out of range 1..{len(j)}", path)
    return j, b


def read_obj_vertices(path: str | os.PathLike) -> np.ndarray:
    """The ``v`` lines of an OBJ, in file order -> (V, 3) float64.

    Unlike trimesh (which splits vertices at UV seams), this keeps the count and
    order that skinning weights index.
    """
    verts = []
    for n, line in enumerate(_read_text(path).splitlines(), 1):
        if line.startswith("v ") or line.startswith("v\t"):
            s = line.split()
            try:
                verts.append([float(s[1]), float(s[2]), float(s[3])])
            except (ValueError, IndexError):
                raise InputError(f"line {n}: cannot parse vertex {line.strip()!r}", path) from None
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3)
