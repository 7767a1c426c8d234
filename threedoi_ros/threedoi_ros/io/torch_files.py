"""Files written by `torch.save` (checkpoints, the authors' annotation files), read without ever
unpickling code: `torch.load(weights_only=True)`, with numpy's numeric scalars and arrays allowed
as data (scripts that build annotations with numpy leave np.float32 values inside the lists)."""

from __future__ import annotations

import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import torch

_ZIP_MAGIC = b"PK\x03\x04"  # torch.save's default format: a zip archive
_PICKLE_PROTOCOL = 0x80  # the legacy format starts with a pickle protocol opcode
_NUMERIC = (np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64)
_NUMERIC += (np.float16, np.float32, np.float64)


class DataFileError(ValueError):
    """A file that `load_weights_only` cannot read; the message is one line naming the file."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")


def _numpy_data() -> list:
    """What pickled numpy numbers need: the array and scalar constructors (under numpy 2's name and
    numpy 1's), ndarray, dtype and the numeric dtype classes. Object arrays stay refused."""
    multiarray = np._core.multiarray if hasattr(np, "_core") else np.core.multiarray
    allowed: list = [np.ndarray, np.dtype, *(type(np.dtype(t)) for t in _NUMERIC)]
    for name in ("_reconstruct", "scalar"):
        function = getattr(multiarray, name)
        allowed += [function, (function, f"numpy.core.multiarray.{name}"), (function, f"numpy._core.multiarray.{name}")]
    return allowed


def load_weights_only(path: str | os.PathLike) -> object:
    """The object `torch.save` stored in `path`, on the CPU, or DataFileError with the reason: no
    such file, empty, not a torch file, code or non-data objects inside (refused for safety), or
    truncated/corrupt."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(path, "no such file")
    with open(path, "rb") as f:
        head = f.read(4)
    if not head:
        raise DataFileError(path, "empty file")
    if head != _ZIP_MAGIC and head[0] != _PICKLE_PROTOCOL:
        raise DataFileError(path, "not a file written by torch.save (neither its zip archive nor its legacy format)")
    try:
        with warnings.catch_warnings(), torch.serialization.safe_globals(_numpy_data()):
            warnings.simplefilter("ignore")  # protocol notes from the safe unpickler, not for users
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "Weights only load failed" in str(exc):
            raise DataFileError(
                path, "it needs arbitrary unpickling (code or non-data objects), refused for safety"
            ) from None
        raise DataFileError(path, f"truncated or corrupt ({_first_line(exc)})") from None
    except Exception as exc:  # torch's readers raise many types (KeyError, RuntimeError, ...) on bad bytes
        raise DataFileError(path, f"truncated or corrupt ({_first_line(exc)})") from None


def plain(value: object) -> object:
    """`value` with numpy scalars turned into Python numbers and numeric arrays into nested lists."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain(v) for v in value)
    return value


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
