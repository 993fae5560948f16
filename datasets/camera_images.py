"""Camera images as the datasets store them: the one place for their encoding.

``trifinger_rl_datasets`` (``TriFingerDatasetEnv.get_image_data``) decodes every stored
image the way the real robot's datasets store them: a PNG of the camera's raw Bayer
mosaic, its pixels grouped by colour into four blocks (which compresses better)::

    PNG decode -> one channel (H, W) uint8, the four colour blocks
    un-reorder -> the Bayer mosaic, red at (0, 0), blue at (1, 1), green elsewhere
                  (OpenCV's "BayerBG" convention, cv2.COLOR_BAYER_BG2RGB)
    demosaic   -> (H, W, 3) RGB, then channel-first (3, H, W)

The simulator renders full RGB, so :func:`encode_frame` goes the other way: it keeps of
every pixel the one colour the mosaic has there and writes the blocks directly (no
intermediate mosaic). The PNG is lossless, so decoding gives back exactly the sampled
pixels; the demosaiced image differs from the rendered one only by the interpolation of
the two missing colours at every pixel (small on smooth images, visible at sharp edges).

Block layout of an encoded image of H x W pixels (a = H / 2, b = W / 2)::

    [0:a, 0:b]  red      mosaic[0::2, 0::2]
    [a:H, 0:b]  blue     mosaic[1::2, 1::2]
    [0:a, b:W]  green    mosaic[0::2, 1::2]
    [a:H, b:W]  green    mosaic[1::2, 0::2]
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

#: the simulator's cameras, in this order within every frame
CAMERA_NAMES = ("camera60", "camera180", "camera300")
N_CAMERAS = len(CAMERA_NAMES)
#: channels of a decoded image (RGB)
N_CHANNELS = 3
#: (height, width) of one camera's image; both even, as the Bayer blocks need
IMAGE_SHAPE = (270, 270)
#: pixels grouped by colour into blocks before compression
REORDER_PIXELS = True
#: the only compression the loader supports: every image compressed on its own
COMPRESSION = "image"
IMAGE_CODEC = "png"
#: zlib level and strategy of the PNG. The encoder runs in the worker's control loop: a
#: rendered three-camera arena frame encodes in 3-5 ms to ~50 kB with level 1 and run-length
#: matching, where the default strategy takes ~7 ms for 60 kB at level 1 and ~10 ms for
#: 57 kB at level 3 (measured on a loaded 2-core machine)
PNG_COMPRESSION_LEVEL = 1
PNG_STRATEGY = cv2.IMWRITE_PNG_STRATEGY_RLE


def image_attrs() -> dict[str, Any]:
    """The attributes the stored ``images`` array carries (what the loader reads)."""
    return {
        "n_cameras": N_CAMERAS,
        "n_channels": N_CHANNELS,
        "image_shape": list(IMAGE_SHAPE),
        "reorder_pixels": REORDER_PIXELS,
        "compression": COMPRESSION,
        "image_codec": IMAGE_CODEC,
    }


def bayer_blocks(rgb: np.ndarray) -> np.ndarray:
    """One camera's (H, W, 3) uint8 RGB image as the reordered Bayer mosaic (H, W) uint8."""
    height, width = rgb.shape[0], rgb.shape[1]
    if rgb.ndim != 3 or rgb.shape[2] != N_CHANNELS or height % 2 or width % 2:
        raise ValueError(f"expected an (even H, even W, 3) RGB image, got {rgb.shape}")
    a, b = height // 2, width // 2
    blocks = np.empty((height, width), dtype=np.uint8)
    blocks[:a, :b] = rgb[0::2, 0::2, 0]
    blocks[a:, :b] = rgb[1::2, 1::2, 2]
    blocks[:a, b:] = rgb[0::2, 1::2, 1]
    blocks[a:, b:] = rgb[1::2, 0::2, 1]
    return blocks


def mosaic_of_blocks(blocks: np.ndarray) -> np.ndarray:
    """The Bayer mosaic of reordered blocks (the inverse of the reorder in :func:`bayer_blocks`)."""
    a, b = blocks.shape[0] // 2, blocks.shape[1] // 2
    mosaic = np.empty_like(blocks)
    mosaic[0::2, 0::2] = blocks[:a, :b]
    mosaic[1::2, 1::2] = blocks[a:, :b]
    mosaic[0::2, 1::2] = blocks[:a, b:]
    mosaic[1::2, 0::2] = blocks[a:, b:]
    return mosaic


def encode_image(rgb: np.ndarray) -> bytes:
    """One camera's (H, W, 3) uint8 RGB image, encoded as the datasets store it."""
    options = [
        cv2.IMWRITE_PNG_COMPRESSION,
        PNG_COMPRESSION_LEVEL,
        cv2.IMWRITE_PNG_STRATEGY,
        PNG_STRATEGY,
    ]
    ok, png = cv2.imencode(".png", bayer_blocks(rgb), options)
    if not ok:
        raise ValueError("PNG encoding failed")
    return png.tobytes()


def encode_frame(rgb: np.ndarray) -> list[bytes]:
    """A camera frame, (n_cameras, H, W, 3) uint8 RGB as the simulator renders it, as one
    encoded image per camera, in camera order."""
    if rgb.ndim != 4 or rgb.shape[0] != N_CAMERAS or rgb.dtype != np.uint8:
        raise ValueError(
            f"expected a ({N_CAMERAS}, H, W, 3) uint8 frame, got {rgb.shape} {rgb.dtype}"
        )
    return [encode_image(rgb[camera]) for camera in range(N_CAMERAS)]


def decode_image(data: bytes | np.ndarray) -> np.ndarray:
    """An encoded image as the loader decodes it: (3, H, W) uint8 RGB, channel-first."""
    blocks = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if blocks is None:
        raise ValueError("not an encoded image")
    rgb = cv2.cvtColor(mosaic_of_blocks(blocks), cv2.COLOR_BAYER_BG2RGB)
    return np.ascontiguousarray(np.transpose(rgb, (2, 0, 1)))
