"""PNG files of RGB images (8-bit, written by Pillow) and a colour map."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from fgloc.core.errors import OutputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"  # the first 8 bytes of every PNG file
# viridis at five stops: dark blue-violet (low) to yellow (high)
VIRIDIS = np.array(
    [(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=float
)


def encode_png(rgb: np.ndarray) -> bytes:
    """The PNG file of an image (height x width x 3, uint8)."""
    image = np.asarray(rgb)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or image.size == 0:
        raise ValueError(f"expected a non-empty H x W x 3 uint8 image, got {image.shape}")
    out = io.BytesIO()
    Image.fromarray(image, mode="RGB").save(out, format="PNG")
    return out.getvalue()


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
