"""A small PNG writer (8-bit RGB, no dependency beyond zlib) and a colour map.

PNG (ISO/IEC 15948): the 8-byte signature, then chunks of length, type, data and the CRC-32
of type and data: IHDR (width, height, bit depth 8, colour type 2 = RGB), IDAT (the zlib
stream of the rows, each led by filter byte 0) and IEND.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from fgloc.core.errors import OutputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# viridis at five stops: dark blue-violet (low) to yellow (high)
VIRIDIS = np.array(
    [(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=float
)


def encode_png(rgb: np.ndarray) -> bytes:
    """The PNG file of an image (height x width x 3, uint8)."""
    image = np.asarray(rgb)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or image.size == 0:
        raise ValueError(f"expected a non-empty H x W x 3 uint8 image, got {image.shape}")
    height, width = image.shape[:2]
    rows = np.concatenate([np.zeros((height, 1), np.uint8), image.reshape(height, -1)], axis=1)
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        PNG_SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
        + _chunk(b"IEND", b"")
    )


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write the image as a PNG file; an `OutputError` if it cannot be written."""
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(encode_png(rgb))
    except OSError as err:
        raise OutputError(f"cannot write {target}: {err.strerror or err}") from err


def colormap(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """Viridis colours (… x 3, uint8) of `values` scaled linearly from `vmin` to `vmax` and
    clipped; NaN maps to the low end (mask it yourself)."""
    t = np.clip((np.asarray(values, dtype=float) - vmin) / (vmax - vmin), 0.0, 1.0)
    t = np.nan_to_num(t, nan=0.0) * (len(VIRIDIS) - 1)
    lo = np.minimum(t.astype(int), len(VIRIDIS) - 2)
    frac = (t - lo)[..., None]
    return np.asarray(np.rint(VIRIDIS[lo] * (1 - frac) + VIRIDIS[lo + 1] * frac), dtype=np.uint8)


def _chunk(kind: bytes, data: bytes) -> bytes:
    crc = zlib.crc32(kind + data) & 0xFFFFFFFF
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)
