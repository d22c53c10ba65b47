"""Camera frames on the bus, and the limits on any image the stack accepts (a camera frame, or
an image sent to a VLM backend): the size is read from the JPEG header, never by decoding it.
"""

from __future__ import annotations

import msgspec

from services.common.contract.checks import check_finite

#: JPEG files start with the SOI marker.
_JPEG_SOI = b"\xff\xd8"

#: Largest camera image accepted on the bus or sent to a VLM backend: 8 MiB of JPEG and at
#: most 4096 px a side, far above the sim's frames (docs/design/bus.md, "Payload limits").
#: Larger ones are rejected with one line, never decoded (a small JPEG can declare a huge size:
#: a decompression bomb).
MAX_IMAGE_BYTES = 8 * 1024 * 1024
MAX_IMAGE_SIDE_PX = 4096

#: Start-of-frame markers (SOF0..SOF15 without DHT C4, JPG C8, DAC CC): they carry the size.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` in pixels from a JPEG's frame header, without decoding it.

    None when ``data`` is not a JPEG or its header ends before a start-of-frame marker.
    """
    if not data.startswith(_JPEG_SOI):
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            return None
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                return None
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        if length < 2:
            return None
        i += 2 + length
    return None


def check_image_size(name: str, jpeg: bytes) -> None:
    """Raise ValueError (one line) if ``jpeg`` exceeds :data:`MAX_IMAGE_BYTES` or its header
    declares a side over :data:`MAX_IMAGE_SIDE_PX`."""
    if len(jpeg) > MAX_IMAGE_BYTES:
        raise ValueError(
            f"{name} is {len(jpeg) / 2**20:.1f} MiB, over the {MAX_IMAGE_BYTES // 2**20} MiB "
            "image limit"
        )
    size = jpeg_size(jpeg)
    if size is not None and max(size) > MAX_IMAGE_SIDE_PX:
        raise ValueError(
            f"{name} is {size[0]}x{size[1]} px, over the {MAX_IMAGE_SIDE_PX} px a side image limit"
        )


class CameraFrame(msgspec.Struct, frozen=True):
    """One rendered camera image of step ``step`` (sim, ~1 Hz), JPEG-encoded.

    ``width``/``height`` are the image size in pixels (560×560 by default). At most
    :data:`MAX_IMAGE_BYTES` of JPEG and :data:`MAX_IMAGE_SIDE_PX` a side (declared and in the
    JPEG header).
    """

    step: int
    sim_time_s: float
    jpeg: bytes
    width: int
    height: int

    def __post_init__(self) -> None:
        check_finite("CameraFrame.sim_time_s", self.sim_time_s)
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"CameraFrame size must be positive, got {self.width}x{self.height}")
        if not self.jpeg.startswith(_JPEG_SOI):
            raise ValueError("CameraFrame.jpeg is not a JPEG (missing FF D8 start marker)")
        if self.width > MAX_IMAGE_SIDE_PX or self.height > MAX_IMAGE_SIDE_PX:
            raise ValueError(
                f"CameraFrame size {self.width}x{self.height} is over the "
                f"{MAX_IMAGE_SIDE_PX} px a side image limit"
            )
        check_image_size("CameraFrame.jpeg", self.jpeg)
