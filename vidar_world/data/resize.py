"""Resize a clip's camera images to the model's input size and scale the intrinsics to match.

Pixel convention (the project's, as SynthTown renders; see
`vidar_world/world/sensors.py`): pixel `(row i, column j)` covers
`u in [j, j + 1), v in [i, i + 1)`, its centre is `(j + 0.5, i + 0.5)`, and
`K @ p_cam` gives `(u, v)` in those units. PIL's resize uses the same picture
(output pixel centre `j + 0.5` samples input `(j + 0.5) * W / w`), so scaling is
a plain `K' = diag(sx, sy, 1) @ K` with `sx = w / W`, `sy = h / H`: no
half-pixel term. (nuScenes calibrations put pixel centres at integers, OpenCV's
habit; the reader and writer shift `cx, cy` by 0.5 at the boundary.)

`tests/test_nuscenes.py` checks this on pixels: a projected 3-D point drawn
into an image lands on the scaled projection after resizing.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from PIL import Image

from vidar_world.clip import Clip


def _size(size) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"image size must be (h, w), got {size!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"image size must be positive (h, w), got {size!r}")
    return h, w


def scale_intrinsics(K: np.ndarray, src_hw, dst_hw) -> np.ndarray:
    """Intrinsics `[..., 3, 3]` of images of size `src_hw = (H, W)` -> those of `dst_hw = (h, w)`.

    Returns the same dtype as `K`; pixel convention in the module docstring.
    """
    (H, W), (h, w) = _size(src_hw), _size(dst_hw)
    sx, sy = w / W, h / H
    S = np.diag([sx, sy, 1.0])
    K = np.asarray(K)
    return (S @ K.astype(np.float64)).astype(K.dtype)


def resize_image(image: np.ndarray, size) -> np.ndarray:
    """`[h, w, 3]` uint8 -> `[size[0], size[1], 3]` uint8 (PIL bilinear, antialiased when shrinking)."""
    h, w = _size(size)
    if image.shape[:2] == (h, w):
        return image
    return np.asarray(Image.fromarray(image).resize((w, h), Image.BILINEAR))


def resize_clip(clip: Clip, size) -> Clip:
    """A copy of `clip` with images `[H, 6, size[0], size[1], 3]` and the intrinsics scaled to match.

    Everything else (extrinsics, poses, LiDAR, actions) is untouched; `meta`
    records the original size. A clip already at `size` is returned as is.
    """
    h, w = _size(size)
    H0, W0 = clip.images.shape[2:4]
    if (H0, W0) == (h, w):
        return clip
    images = np.stack([np.stack([resize_image(im, (h, w)) for im in frame]) for frame in clip.images])
    meta = dict(clip.meta)
    meta.setdefault("original_image_size", [int(H0), int(W0)])
    return dataclasses.replace(clip, images=images, intrinsics=scale_intrinsics(clip.intrinsics, (H0, W0), (h, w)), meta=meta)
