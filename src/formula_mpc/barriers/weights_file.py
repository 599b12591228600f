"""Weights files: safetensors read and written by the ``safetensors`` package, and the sidecar.

A weights file is safetensors (an 8-byte little-endian header length, a JSON header, raw
little-endian tensors). The ``safetensors`` package (its numpy API, no torch) parses,
validates and writes it; around it this module keeps the guards of an input boundary:

- the file's size is capped (:data:`MAX_WEIGHTS_BYTES`) before anything is read, and the
  header's length (:data:`MAX_HEADER_BYTES`) before the package parses it;
- the header is validated (by the package: offsets, shapes, dtypes, coverage of the body)
  and its tensors checked (float32 or float64, at most :data:`MAX_WEIGHTS_BYTES` of data)
  before any tensor is read;
- every failure is a one-line :class:`WeightsError` naming the file.

The writer is deterministic: the package orders the tensors by dtype and name but writes
``__metadata__`` in hash order, which changes from one process to the next, so its header
is serialized again with sorted keys (compact, space-padded to 8 bytes as the format
allows). Equal weights and metadata then give equal bytes and sha256, the bytes of the
shipped default included (tested).

A JSON sidecar with the same stem records how the weights were made and the file's
sha256, which :func:`read_sidecar` checks.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
import safetensors.numpy
from numpy.typing import NDArray

from formula_mpc.errors import InputError

Array = NDArray[np.float64]

MAX_WEIGHTS_BYTES = 1 << 22
"""Largest weights file read (4 MiB; the network's tensors take 35 kB)."""
MAX_HEADER_BYTES = 1 << 20
"""Largest safetensors JSON header read (1 MiB; the network's takes under 1 kB)."""
MAX_SIDECAR_BYTES = 1 << 22
"""Largest sidecar read (4 MiB)."""

_DTYPES = {"F64": np.dtype("<f8"), "F32": np.dtype("<f4")}
"""The tensor dtypes read, by their safetensors names."""


class WeightsError(InputError):
    """A weights file or its sidecar is missing, damaged, uncertified or does not match the
    scenario; the message is one line."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB chunks)."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _read_capped(path: Path, limit: int, what: str) -> bytes:
    """The bytes of ``path``, refusing a missing file or one above ``limit`` bytes before
    reading it (and reading at most ``limit + 1`` bytes should it grow meanwhile)."""
    if not path.is_file():
        raise WeightsError(f"{path}: {what} not found")
    size = path.stat().st_size
    if size > limit:
        raise WeightsError(f"{path}: {what} of {size} bytes exceeds the {limit}-byte limit")
    with path.open("rb") as handle:
        data = handle.read(limit + 1)
    if len(data) > limit:
        raise WeightsError(f"{path}: {what} exceeds the {limit}-byte limit")
    return data


def _check_size_and_header_length(path: Path) -> None:
    """Refuse a missing or oversized file, and a header length prefix that is longer than
    :data:`MAX_HEADER_BYTES` or than the file, reading only the 8-byte prefix."""
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found")
    size = path.stat().st_size
    if size > MAX_WEIGHTS_BYTES:
        raise WeightsError(
            f"{path}: weights file of {size} bytes exceeds the {MAX_WEIGHTS_BYTES}-byte limit"
        )
    with path.open("rb") as handle:
        prefix = handle.read(8)
    if len(prefix) < 8:
        raise WeightsError(f"{path}: truncated weights file ({len(prefix)} bytes, no header)")
    (header_len,) = struct.unpack("<Q", prefix)
    if header_len > MAX_HEADER_BYTES or 8 + header_len > size:
        raise WeightsError(
            f"{path}: truncated or invalid weights file (header of {header_len} bytes, "
            f"file of {size} bytes)"
        )


def read_safetensors(path: Path) -> tuple[dict[str, Array], dict[str, str]]:
    """Read a safetensors file with the ``safetensors`` package (float32 or float64 only).

    The file's size and header length are checked first; the package then parses and
    validates the header, and every tensor's dtype and size are checked before any
    tensor is read.

    Args:
        path: The ``.safetensors`` file (at most :data:`MAX_WEIGHTS_BYTES`).

    Returns:
        ``(tensors, metadata)``: float64 arrays by name, and the header's ``__metadata__``
        (both with sorted keys).

    Raises:
        WeightsError: when the file is missing, too large, truncated, not a valid
            safetensors file, or holds a tensor other than float32 or float64.
    """
    path = Path(path)
    _check_size_and_header_length(path)
    try:
        with safetensors.safe_open(str(path), framework="numpy") as handle:
            metadata = handle.metadata() or {}
            names = sorted(handle.keys())
            total = 0
            for name in names:
                view = handle.get_slice(name)
                dtype = _DTYPES.get(view.get_dtype())
                if dtype is None:
                    raise WeightsError(
                        f"{path}: tensor {name!r} has dtype {view.get_dtype()}, expected F64 or F32"
                    )
                total += dtype.itemsize * math.prod(view.get_shape())
            if total > MAX_WEIGHTS_BYTES:
                raise WeightsError(
                    f"{path}: tensors of {total} bytes exceed the {MAX_WEIGHTS_BYTES}-byte limit"
                )
            tensors = {name: handle.get_tensor(name).astype(np.float64) for name in names}
    except safetensors.SafetensorError as exc:
        raise WeightsError(f"{path}: invalid safetensors file ({exc})") from None
    except OSError as exc:
        raise WeightsError(f"{path}: cannot read the weights file ({exc})") from None
    return tensors, {str(key): str(metadata[key]) for key in sorted(metadata)}


def write_safetensors(path: Path, tensors: dict[str, Array], metadata: dict[str, str]) -> None:
    """Write float64 tensors as safetensors with the package, byte-for-byte deterministically.

    The package lays the tensors out in name order (all float64); the header is then
    serialized again with sorted keys and no spaces, padded with spaces to a multiple of
    8 bytes, so the same arrays and metadata always give the same file and sha256 (module
    docstring).

    Args:
        path: Output file.
        tensors: Arrays by name; written as little-endian float64.
        metadata: String entries of the header's ``__metadata__``.
    """
    arrays = {name: np.ascontiguousarray(tensors[name], dtype="<f8") for name in sorted(tensors)}
    entries = {str(key): str(metadata[key]) for key in sorted(metadata)}
    data = safetensors.numpy.save(arrays, metadata=entries)
    (header_len,) = struct.unpack_from("<Q", data)
    header = json.loads(data[8 : 8 + header_len])
    text = json.dumps(header, separators=(",", ":"), sort_keys=True).encode("utf-8")
    text += b" " * (-len(text) % 8)
    Path(path).write_bytes(struct.pack("<Q", len(text)) + text + data[8 + header_len :])


def read_sidecar(weights_path: Path) -> dict[str, Any]:
    """Load the JSON sidecar of a weights file and check the file's sha256 against it.

    Raises:
        WeightsError: when the sidecar is missing, too large or invalid, or the sha256
            differs.
    """
    weights_path = Path(weights_path)
    sidecar = weights_path.with_suffix(".json")
    raw = _read_capped(sidecar, MAX_SIDECAR_BYTES, f"sidecar {sidecar.name}")
    try:
        info = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise WeightsError(f"{sidecar}: invalid JSON ({exc})") from None
    expected = info.get("sha256") if isinstance(info, dict) else None
    if not isinstance(expected, str):
        raise WeightsError(f"{sidecar}: no 'sha256' entry")
    actual = sha256_file(weights_path)
    if actual != expected:
        raise WeightsError(
            f"{weights_path}: sha256 {actual[:12]}... does not match the sidecar's "
            f"{expected[:12]}... (file changed or wrong sidecar)"
        )
    return info


__all__ = [
    "MAX_HEADER_BYTES",
    "MAX_SIDECAR_BYTES",
    "MAX_WEIGHTS_BYTES",
    "WeightsError",
    "read_safetensors",
    "read_sidecar",
    "sha256_file",
    "write_safetensors",
]
