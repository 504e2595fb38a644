"""Unpickling downloaded files without running code from them: only the reconstruction functions of the
array types the files hold are resolved; any other class or function is refused in one line.

OakInk2 annotations hold torch tensors (rebuilt from storages, whose bytes are read back here with
``torch.load(weights_only=True)``, not the unrestricted loader plain pickle would use); MANO model files
hold numpy arrays, scipy sparse matrices and chumpy objects (mapped to a stand-in by the MANO reader).
"""

from __future__ import annotations

import codecs
import collections
import copyreg
import io
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from dexfuture.data.oakink2.layout import OakInk2Error


def _numpy_and_builtins() -> dict[tuple[str, str], Any]:
    try:  # numpy >= 2
        from numpy._core import multiarray
    except ImportError:  # numpy 1.x
        from numpy.core import multiarray
    allowed: dict[tuple[str, str], Any] = {
        ("copy_reg", "_reconstructor"): copyreg._reconstructor,  # Python-2 name (protocols 0 and 1)
        ("copyreg", "_reconstructor"): copyreg._reconstructor,
        ("__builtin__", "object"): object,
        ("builtins", "object"): object,
        ("__builtin__", "set"): set,
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("_codecs", "encode"): codecs.encode,  # how protocol-2 pickles written by Python 3 carry bytes
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = multiarray._reconstruct
        allowed[(mod, "scalar")] = multiarray.scalar
    return allowed


def sparse_matrices() -> dict[tuple[str, str], Any]:
    import scipy.sparse as sp

    allowed = {}
    for fmt in ("csc", "csr", "coo"):
        cls = getattr(sp, f"{fmt}_matrix")
        for mod in (f"scipy.sparse.{fmt}", f"scipy.sparse._{fmt}"):
            allowed[(mod, f"{fmt}_matrix")] = cls
    return allowed


def _storage_from_bytes(data: bytes):
    import torch

    return torch.load(io.BytesIO(data), weights_only=True)


def torch_tensors() -> dict[tuple[str, str], Any]:
    import torch

    return {
        ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
        ("torch._utils", "_rebuild_tensor"): torch._utils._rebuild_tensor,
        ("torch.storage", "_load_from_bytes"): _storage_from_bytes,
    }


class RestrictedUnpickler(pickle.Unpickler):
    """``find_class`` resolves ``(module, name)`` from ``allowed`` (plus numpy and builtins), or through
    ``substitute`` (e.g. chumpy → a stand-in), and refuses everything else naming ``path`` and ``what``."""

    def __init__(
        self,
        file: BinaryIO,
        *,
        path: Path,
        what: str,
        allowed: dict[tuple[str, str], Any] | None = None,
        substitute: Callable[[str, str], Any | None] | None = None,
        encoding: str = "ASCII",
    ) -> None:
        super().__init__(file, encoding=encoding)
        self._path, self._what = path, what
        self._allowed = {**_numpy_and_builtins(), **(allowed or {})}
        self._substitute = substitute

    def find_class(self, module: str, name: str):
        if self._substitute is not None:
            found = self._substitute(module, name)
            if found is not None:
                return found
        found = self._allowed.get((module, name))
        if found is None:
            raise OakInk2Error(f"{self._path}: refuses to unpickle {module}.{name} ({self._what})")
        return found
