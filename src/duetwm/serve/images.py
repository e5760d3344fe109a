"""Undo the client's image resize so the encoder sees frames prepared as in training.

Robot clients shrink their camera frames (DROID: 1280 x 720) to the server's ``image_resolution``
before sending them, in one of two ways:

- ``pad``: letterboxed, aspect ratio kept, black bands added (openpi-client's
  ``image_tools.resize_with_pad``, used by openpi's DROID example);
- ``squash``: stretched to the target size (RoboArena's evaluation client, ``image_tools.resize``).

The world model was trained on frames resized by ``data.resize`` (``squash`` the whole frame to a
square, or ``crop`` the centred square first; the encoder then squashes to its input size).
:func:`prepare_image` turns a received image back into the region of the camera frame training saw,
so the encoder's own squash finishes the job: the pad bands are cut off, and for ``crop`` models the
columns (or rows) outside the original frame's centred square are dropped.
"""

from __future__ import annotations

import numpy as np

from duetwm.errors import DuetError

# Mean value above which a band the client should have padded black is taken as picture content.
PAD_BAND_MAX_MEAN = 12.0


class ClientResizeError(DuetError, ValueError):
    """A received image does not look like the declared client resize (e.g. no black pad bands)."""


def pad_box(image_hw: tuple[int, int], camera_hw: tuple[int, int]) -> tuple[int, int, int, int]:
    """``(top, left, height, width)`` of the picture inside a frame of ``camera_hw`` letterboxed to ``image_hw``.

    The same arithmetic as openpi-client's ``resize_with_pad`` (scale by the larger ratio, truncate,
    centre with integer division).
    """
    h, w = image_hw
    ch, cw = camera_hw
    ratio = max(cw / w, ch / h)
    new_h, new_w = int(ch / ratio), int(cw / ratio)
    return (h - new_h) // 2, (w - new_w) // 2, new_h, new_w


def prepare_image(
    image: np.ndarray, client_resize: str, data_resize: str, camera_hw: tuple[int, int], key: str = "image"
) -> np.ndarray:
    """``uint8 [H, W, 3]`` as received -> the part of the camera frame the model's ``data.resize`` keeps.

    Args:
        image: the received image.
        client_resize: ``pad``, ``squash`` or ``none`` (the image has the camera's aspect ratio).
        data_resize: the model's training resize, ``squash`` or ``crop``.
        camera_hw: ``(height, width)`` of the camera frames before the client resized them.
        key: request key named in errors.
    """
    h, w = image.shape[:2]
    if client_resize == "pad":
        top, left, ph, pw = pad_box((h, w), camera_hw)
        bands = [image[:top], image[top + ph :], image[:, :left], image[:, left + pw :]]
        bright = [float(b.mean()) for b in bands if b.size]
        if bright and max(bright) > PAD_BAND_MAX_MEAN:
            raise ClientResizeError(
                f"'{key}': serve.client_resize is 'pad' but the {h}x{w} image has no black bands where "
                f"a letterboxed {camera_hw[1]}x{camera_hw[0]} frame would (band mean {max(bright):.0f}); "
                "a client that stretches its images needs --client-resize squash"
            )
        image, aspect = image[top : top + ph, left : left + pw], camera_hw[1] / camera_hw[0]
    elif client_resize == "squash":
        aspect = camera_hw[1] / camera_hw[0]
    elif client_resize == "none":
        aspect = w / h
    else:
        raise DuetError(f"serve.client_resize = {client_resize!r}: must be 'pad', 'squash' or 'none'")
    if data_resize == "crop":  # the centred square of the camera frame, in this image's pixels
        h, w = image.shape[:2]
        if aspect >= 1:
            keep = max(1, round(w / aspect))
            left = (w - keep) // 2
            image = image[:, left : left + keep]
        else:
            keep = max(1, round(h * aspect))
            top = (h - keep) // 2
            image = image[top : top + keep]
    elif data_resize != "squash":
        raise DuetError(f"data.resize = {data_resize!r}: must be 'squash' or 'crop'")
    return np.ascontiguousarray(image)
