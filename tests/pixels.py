"""Pixel checks for the render tests (test_render, test_render_live): what a deterministic
render of a view holds."""

from __future__ import annotations

import io
from collections import Counter
from dataclasses import dataclass

import numpy as np
from PIL import Image
from scipy import ndimage

BACKGROUND_TOLERANCE = 4  # a channel this close to the background's is background
WHITE_MIN = 200  # truth is white: every channel at least this
COLOUR_SPREAD = 40  # a pixel whose channels spread this far is in colour, not grey
VIEWER_SIZE = (960, 600)  # logical points: smaller paints faster on a software renderer
WORLD = "world now"  # the 3D view of the nodes now


@dataclass
class Blob:
    """One drawn thing: its pixels and its bounding box (height, width), in pixels."""

    area_px: int
    height_px: int
    width_px: int


def rgb(png: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(png)) as image:
        return np.asarray(image.convert("RGB")).astype(int)


def background(image: np.ndarray) -> tuple[int, int, int]:
    """The most common colour."""
    counts = Counter(map(tuple, image.reshape(-1, 3)[::5]))
    r, g, b = counts.most_common(1)[0][0]
    return (int(r), int(g), int(b))


def foreground(image: np.ndarray) -> np.ndarray:
    """Pixels that differ from the background, the image's 2-pixel border left out (a
    view's frame)."""
    mask = np.abs(image - np.array(background(image))).max(axis=2) > BACKGROUND_TOLERANCE
    mask[:2, :] = mask[-2:, :] = False
    mask[:, :2] = mask[:, -2:] = False
    return mask


def blobs(image: np.ndarray, grow_px: int = 2, min_area_px: int = 10) -> list[Blob]:
    """The drawn things: foreground pixels within `grow_px` of each other are one thing
    (a marker and its label box, the wires of one ellipsoid)."""
    mask = foreground(image)
    labels, _ = ndimage.label(ndimage.binary_dilation(mask, iterations=grow_px))
    out = []
    for k, box in enumerate(ndimage.find_objects(labels), start=1):
        if box is None:
            continue
        area = int(np.sum(mask[box] & (labels[box] == k)))
        if area >= min_area_px:
            out.append(Blob(area, box[0].stop - box[0].start, box[1].stop - box[1].start))
    return out


def white_pixels(image: np.ndarray) -> int:
    return int(np.sum(image.min(axis=2) >= WHITE_MIN))


def coloured_share(image: np.ndarray) -> float:
    """The share of the image in colour: data, not the greys of a view's axes, grid and
    frame."""
    return float(np.mean(image.max(axis=2) - image.min(axis=2) > COLOUR_SPREAD))


def drawn_share(image: np.ndarray) -> float:
    """The share of the image that is not background."""
    return float(np.mean(foreground(image)))
