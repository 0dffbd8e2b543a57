"""sensor_msgs/Image payloads <-> RGB uint8 arrays, pure numpy (no rclpy), so the nodes, the replay and the tests
decode images the same way.

``decode_image`` takes the message's fields rather than the message, so it also works on bag records that were
deserialised without rclpy (rosbags / mcap). Every inconsistency (unsupported encoding, a row stride that cannot
hold a row, a payload whose length is not step * height, ...) raises ``ImageDecodeError`` naming the field and
the numbers, because a silently mis-strided image would still "localize" — just wrongly.
"""

from __future__ import annotations

import numpy as np

# encoding -> (channels, bytes per channel); the only formats a camera driver commonly publishes that map to RGB
# without demosaicing or colour-space conversion.
SUPPORTED_ENCODINGS: dict[str, tuple[int, int]] = {
    "rgb8": (3, 1),
    "bgr8": (3, 1),
    "rgba8": (4, 1),
    "bgra8": (4, 1),
    "mono8": (1, 1),
    "mono16": (1, 2),
}


class ImageDecodeError(ValueError):
    """An image message that cannot be turned into an RGB uint8 array; the message names what is inconsistent."""


def decode_image(encoding: str, width: int, height: int, step: int, data: bytes, is_bigendian: int = 0) -> np.ndarray:
    """Decode a sensor_msgs/Image payload into an RGB uint8 array [height, width, 3] (a fresh, writable copy).

    mono8 is replicated to three channels; mono16 is scaled linearly to 8 bits (v * 255 / 65535, i.e. the high
    byte with rounding), honouring ``is_bigendian``; the alpha channel of rgba8/bgra8 is dropped. Rows may be
    padded (step > width * pixel size); the padding is ignored.
    """
    enc = str(encoding)
    if enc not in SUPPORTED_ENCODINGS:
        raise ImageDecodeError(
            f"unsupported image encoding {enc!r}; supported: {', '.join(SUPPORTED_ENCODINGS)}"
        )
    channels, bpc = SUPPORTED_ENCODINGS[enc]
    width, height, step = int(width), int(height), int(step)
    if width <= 0 or height <= 0:
        raise ImageDecodeError(f"image size must be positive, got width={width} height={height}")
    row_bytes = width * channels * bpc
    if step < row_bytes:
        raise ImageDecodeError(
            f"step {step} is smaller than one row of {width} px of {enc} ({row_bytes} bytes)"
        )
    if step % bpc:
        raise ImageDecodeError(f"step {step} is not a multiple of the {bpc}-byte channel size of {enc}")
    buf = memoryview(data).cast("B") if not isinstance(data, (bytes, bytearray)) else data
    expected = step * height
    if len(buf) != expected:
        raise ImageDecodeError(
            f"data has {len(buf)} bytes but step * height = {step} * {height} = {expected}"
        )

    if bpc == 1:
        rows = np.frombuffer(buf, dtype=np.uint8).reshape(height, step)
        px = rows[:, :row_bytes].reshape(height, width, channels)
    else:
        dtype = np.dtype(">u2" if is_bigendian else "<u2")
        rows16 = np.frombuffer(buf, dtype=dtype).reshape(height, step // bpc)
        px16 = rows16[:, : width * channels].reshape(height, width, channels).astype(np.uint32)
        px = ((px16 * 255 + 32767) // 65535).astype(np.uint8)

    if enc in ("rgb8", "rgba8"):
        out = px[:, :, :3]
    elif enc in ("bgr8", "bgra8"):
        out = px[:, :, 2::-1]
    else:  # mono
        out = np.repeat(px, 3, axis=2)
    if bpc == 1 and channels > 1:
        # A view into the message buffer (read-only, maybe strided): copy so callers own a writable image.
        return np.array(out, dtype=np.uint8, order="C", copy=True)
    return np.ascontiguousarray(out, dtype=np.uint8)


def encode_image_rgb8(img: np.ndarray) -> tuple[str, int, bytes]:
    """RGB uint8 [H, W, 3] -> ("rgb8", step, bytes) for a sensor_msgs/Image (rows unpadded, step = 3 * W).

    Returns bytes (not the array) because assigning bytes to ``Image.data`` is much faster in rclpy.
    """
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise ImageDecodeError(f"encode_image_rgb8 needs a uint8 image, got dtype {a.dtype}")
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] <= 0 or a.shape[1] <= 0:
        raise ImageDecodeError(f"encode_image_rgb8 needs an [H, W, 3] image, got shape {a.shape}")
    return "rgb8", int(a.shape[1]) * 3, np.ascontiguousarray(a).tobytes()
