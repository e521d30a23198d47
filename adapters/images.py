"""Images decoded within limits: the header read and checked before any pixel is allocated, colour decoded
at a reduced scale where JPEG allows, 16-bit depth PNGs; every failure an InputError naming the file."""
from __future__ import annotations

import io
import os
import re
import warnings

import cv2
import numpy as np
from PIL import Image, UnidentifiedImageError

from ..core.errors import InputError
from .files import read_bytes

# Untrusted headers size allocations: everything below is checked before anything is allocated from it.
MAX_PIXELS = 64_000_000  # a decoded image (a 48-megapixel photo fits; 8K video is 33)
MAX_IMAGE_BYTES = 256 << 20  # an image file; a compressed one is never larger than its raw pixels
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
HEADER_ERRORS = (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, IndexError, TypeError,
                 Image.DecompressionBombError)
# Our own pixel limit is below Pillow's, so every image Pillow would warn about is refused here in one line;
# its warning would print a second.
warnings.filterwarnings("ignore", category=Image.DecompressionBombWarning)


def image_header(path: str | os.PathLike, data: bytes | None = None) -> tuple[int, int, str]:
    """(W, H, Pillow mode) from an image's header alone (of `data`, or of the file), checked against MAX_PIXELS.

    Pillow reads only the header here; decoding is OpenCV's, after this check, so a small file that claims
    a huge image is refused before its pixels are allocated."""
    try:
        with Image.open(io.BytesIO(data) if data is not None else path) as img:
            (W, H), mode = img.size, img.mode
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except Image.DecompressionBombError as exc:  # Pillow's own limit, far above ours: it says the pixel count
        count = re.search(r"\((\d+) pixels\)", str(exc))
        raise InputError(path, f"image of {count.group(1) if count else 'too many'} pixels is larger than allowed "
                               f"({MAX_PIXELS})") from None
    except HEADER_ERRORS:
        raise InputError(path, "cannot read as an image (PNG, JPEG, PPM/PGM, BMP, TIFF or WebP)") from None
    if not (W > 0 and H > 0):
        raise InputError(path, f"image of {W}x{H} pixels")
    if W * H > MAX_PIXELS:
        raise InputError(path, f"image of {W}x{H} is larger than allowed ({MAX_PIXELS} pixels)")
    return W, H, mode


def decode_image(path: str | os.PathLike, data: bytes, flags: int = cv2.IMREAD_UNCHANGED,
                 header: tuple[int, int, str] | None = None) -> np.ndarray:
    """Decode image bytes with OpenCV once their header passed `image_header`; failures name `path`."""
    if header is None:
        image_header(path, data)
    # Caught here, not by the decoder: libpng would print its own complaint to stderr before failing.
    if data[:8] == PNG_MAGIC and data[-12:] != PNG_END:
        raise InputError(path, "truncated PNG (no IEND chunk at the end)")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as exc:  # OpenCV's own limits and allocation failures
        raise InputError(path, f"cannot decode image: {exc.err or exc}") from None
    if img is None:
        raise InputError(path, "cannot decode image (truncated or not an image)")
    return img


# cv2.imdecode's flag for colour decoded at 1/s (JPEG: by its DCT scaling, to ceil(W / s) x ceil(H / s)).
REDUCED_COLOR = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}


def reduced_camera(K: np.ndarray, size: tuple[int, int], s: int) -> tuple[np.ndarray, tuple[int, int]]:
    """3x3 K and (W, H) of an image decoded at 1/s: its pixel u covers native pixels s u .. s u + s - 1, centred
    at s u + (s - 1) / 2, which is a resize by 1/s (fx / s, (cx + 0.5) / s - 0.5; docs/FORMAT.md)."""
    K = np.array(np.asarray(K, np.float64)[:3, :3], copy=True)
    K[:2] /= s
    K[0, 2] += 0.5 / s - 0.5
    K[1, 2] += 0.5 / s - 0.5
    return K, reduced_size(size, s)


def reduced_size(size: tuple[int, int], s: int) -> tuple[int, int]:
    """(W, H) of an image decoded at 1/s: libjpeg rounds up."""
    return -(-size[0] // s), -(-size[1] // s)


def decode_color(path: str | os.PathLike, data: bytes, size: tuple[int, int], s: int = 1) -> np.ndarray:
    """A colour image of native `size` (its header checked first) as BGR, decoded at 1/s (REDUCED_COLOR)."""
    W, H, _ = image_header(path, data)
    if (W, H) != tuple(size):
        raise InputError(path, f"colour is a {W}x{H} image, expected {size[0]}x{size[1]}")
    img = decode_image(path, data, REDUCED_COLOR[s], (W, H, ""))
    want = reduced_size(size, s)
    if img.shape[1::-1] != want:  # a decoder that cannot scale (not a JPEG) shrinks by its own rounding
        raise InputError(path, f"decoded at 1/{s} to {img.shape[1]}x{img.shape[0]}, expected {want[0]}x{want[1]}")
    return img


def read_image(path: str | os.PathLike, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode an image file with OpenCV, its size checked from the header first; every failure is an
    InputError naming the file."""
    path = str(path)
    data = read_bytes(path, MAX_IMAGE_BYTES)
    if not data:
        raise InputError(path, "file is empty")
    return decode_image(path, data, flags)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """An 8-bit colour image as RGB uint8 (H, W, 3)."""
    img = read_image(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_uint16(path: str | os.PathLike, size: tuple[int, int] | None = None) -> np.ndarray:
    """A single-channel 16-bit image (depth PNGs); refuses 8-bit or colour files and wrong sizes, from the
    header where it can (before decoding)."""
    path = str(path)
    data = read_bytes(path, MAX_IMAGE_BYTES)
    if not data:
        raise InputError(path, "file is empty")
    header = W, H, mode = image_header(path, data)
    if mode in ("P", "1", "L", "LA", "PA", "RGB", "RGBA", "CMYK", "YCbCr"):
        raise InputError(path, f"expected a 16-bit single-channel image, got a {mode} image")
    if size is not None and (W, H) != tuple(size):
        raise InputError(path, f"size {W}x{H} differs from the expected {size[0]}x{size[1]}")
    img = decode_image(path, data, cv2.IMREAD_UNCHANGED, header)
    if img.dtype != np.uint16 or img.ndim != 2:
        raise InputError(path, f"expected a 16-bit single-channel image, got {img.dtype} with shape {img.shape}")
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(path, f"size {img.shape[1]}x{img.shape[0]} differs from the expected {size[0]}x{size[1]}")
    return img
