"""Reading ``.npz`` members from untrusted files: the header is checked before any data is read.

``np.load`` allocates an array as large as its header claims before anything can
look at it, so a hostile file could ask for terabytes. :func:`read_checked_member`
reads the member's ``.npy`` header (format 1.0 or 2.0) first, hands its shape and
dtype (and its name) to the caller's ``check`` (which raises to refuse), and only then reads the
data, never unpickling (``allow_pickle=False``). Used by certificates
(:mod:`followset.certificate`) and training run folders (:mod:`training.runfolder`).
"""

from __future__ import annotations

import zipfile
from typing import Callable

import numpy as np

__all__ = ["NpyHeaderError", "read_checked_member"]


class NpyHeaderError(ValueError):
    """A member whose ``.npy`` header cannot be read (unsupported format version)."""


def read_checked_member(zf: zipfile.ZipFile, name: str, check: Callable[[str, tuple, np.dtype], None]) -> np.ndarray:
    """The array ``name`` (member ``name.npy``) of the open archive ``zf``, after ``check(name, shape, dtype)``.

    ``check`` raises to refuse the member (its exception propagates unchanged);
    an unsupported ``.npy`` version raises :class:`NpyHeaderError`.
    """
    with zf.open(f"{name}.npy") as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise NpyHeaderError(f"array {name!r}: unsupported .npy version {version}")
    check(name, shape, dtype)
    with zf.open(f"{name}.npy") as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)
