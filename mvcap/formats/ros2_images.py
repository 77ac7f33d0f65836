"""Images of ROS 2 bags: raw ``sensor_msgs/Image`` pixels to OpenCV images, PNG encoding, format sniffing.

A CompressedImage's JPEG or PNG bytes pass through untouched; a raw Image is converted to 8-bit BGR (or
kept as grey) and encoded losslessly as PNG, so that both hand the detector the same encoded images.

References
----------
ROS 2 ``sensor_msgs/Image`` encodings (``sensor_msgs/image_encodings.hpp``); ``cv_bridge``'s Bayer mapping.
"""

from __future__ import annotations

import cv2
import numpy as np

from mvcap.formats.ros2_topics import Ros2BagError, UnsupportedImageError

__all__ = ["PNG_COMPRESSION", "RAW_ENCODINGS", "encode_png", "image_format", "raw_image_to_array"]

#: Raw ``sensor_msgs/Image`` encodings mvcap converts: name -> (channels, bytes per channel).
RAW_ENCODINGS: dict[str, tuple[int, int]] = {
    "bgr8": (3, 1),
    "rgb8": (3, 1),
    "bgra8": (4, 1),
    "rgba8": (4, 1),
    "mono8": (1, 1),
    "8UC1": (1, 1),
    "8UC3": (3, 1),
    "mono16": (1, 2),
    "bayer_rggb8": (1, 1),
    "bayer_bggr8": (1, 1),
    "bayer_gbrg8": (1, 1),
    "bayer_grbg8": (1, 1),
    "yuv422": (2, 1),
    "uyvy": (2, 1),
    "yuv422_yuy2": (2, 1),
    "yuyv": (2, 1),
}
# OpenCV names a Bayer pattern by its second row's first two pixels, so ROS's RGGB is OpenCV's BG
# (the mapping cv_bridge uses; checked by demosaicing a known mosaic in the tests).
_COLOR_CONVERSIONS: dict[str, int] = {
    "rgb8": cv2.COLOR_RGB2BGR,
    "bgra8": cv2.COLOR_BGRA2BGR,
    "rgba8": cv2.COLOR_RGBA2BGR,
    "bayer_rggb8": cv2.COLOR_BayerBG2BGR,
    "bayer_bggr8": cv2.COLOR_BayerRG2BGR,
    "bayer_gbrg8": cv2.COLOR_BayerGR2BGR,
    "bayer_grbg8": cv2.COLOR_BayerGB2BGR,
    "yuv422": cv2.COLOR_YUV2BGR_UYVY,
    "uyvy": cv2.COLOR_YUV2BGR_UYVY,
    "yuv422_yuy2": cv2.COLOR_YUV2BGR_YUY2,
    "yuyv": cv2.COLOR_YUV2BGR_YUY2,
}
_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: zlib level of the PNGs made from raw images. On a 1280x720 BGR frame with sensor noise (sigma 2 DN)
#: level 1 took 52 ms for 1.44 MB, level 3 89 ms for 1.38 MB, level 6 277 ms for 1.34 MB: noise does
#: not compress, so the fastest level costs only a few per cent of size.
PNG_COMPRESSION = 1


def image_format(data: bytes) -> str | None:
    """``"jpeg"`` or ``"png"`` from an encoded image's magic bytes (a ROS ``format`` string is free text)."""
    if data[:3] == _JPEG_MAGIC:
        return "jpeg"
    if data[:8] == _PNG_MAGIC:
        return "png"
    return None


def raw_image_to_array(
    encoding: str, width: int, height: int, step: int, data: bytes, is_bigendian: bool = False, where: str = "image"
) -> np.ndarray:
    """Pixels of a raw ``sensor_msgs/Image`` as an OpenCV image.

    Parameters
    ----------
    encoding : str
        One of :data:`RAW_ENCODINGS`.
    width, height : int
        Pixels.
    step : int
        Bytes per row, at least ``width * channels * bytes per channel`` (rows may be padded).
    data : bytes
        At least ``step * height`` bytes.
    is_bigendian : bool
        Byte order of 16-bit encodings.
    where : str
        Prefix of error messages (the topic and time).

    Returns
    -------
    image : array of uint8, shape (height, width, 3) BGR, or shape (height, width) for mono8 / 8UC1;
        array of uint16, shape (height, width), for mono16.
        Alpha channels are dropped; Bayer mosaics are demosaiced and YUV 4:2:2 converted to BGR.

    Raises
    ------
    Ros2BagError
        Unsupported encoding, zero or odd (YUV 4:2:2) size, a step shorter than a row, or too little data.
    """
    layout = RAW_ENCODINGS.get(encoding)
    if layout is None:
        raise UnsupportedImageError(
            f"{where}: unsupported Image encoding {encoding!r} (supported: {', '.join(RAW_ENCODINGS)})"
        )
    channels, depth = layout
    if width <= 0 or height <= 0:
        raise Ros2BagError(f"{where}: image size {width}x{height} is empty")
    if channels == 2 and width % 2:
        raise Ros2BagError(f"{where}: a {encoding} image needs an even width, got {width}")
    row_bytes = width * channels * depth
    if step < row_bytes:
        raise Ros2BagError(f"{where}: step {step} is shorter than a {width}-pixel {encoding} row ({row_bytes} bytes)")
    if len(data) < step * height:
        raise Ros2BagError(
            f"{where}: {len(data)} bytes of data for a {width}x{height} image with step {step} "
            f"({step * height} bytes needed)"
        )
    rows = np.frombuffer(data, dtype=np.uint8, count=step * height).reshape(height, step)[:, :row_bytes]
    if depth == 2:
        dtype = np.dtype(">u2" if is_bigendian else "<u2")
        return np.ascontiguousarray(rows).view(dtype).reshape(height, width).astype(np.uint16)
    pixels = rows.reshape(height, width, channels) if channels > 1 else rows
    conversion = _COLOR_CONVERSIONS.get(encoding)
    if conversion is not None:
        try:
            return cv2.cvtColor(np.ascontiguousarray(pixels), conversion)
        except cv2.error as exc:
            raise Ros2BagError(f"{where}: cannot convert the {width}x{height} {encoding} image to BGR") from exc
    return np.ascontiguousarray(pixels)


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG of an OpenCV image (BGR or grey, 8 or 16 bits); identical input gives identical bytes."""
    ok, buffer = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise Ros2BagError(f"cannot encode a {image.shape} {image.dtype} image as PNG")
    return buffer.tobytes()
