"""The one camera preprocessing used by training and by closed-loop agents, so their inputs match.

:func:`prepare_camera` crops (optionally) and resizes an RGB frame to the model's ``image_size`` with PIL's
bilinear filter and returns ``uint8 [H, W, 3]``; :func:`to_chw_tensor` turns that into the ``image`` entry of
a sample (``uint8 [3, H, W]``, not normalised: the image encoder normalises). Training reads JPEGs through
:func:`open_camera_jpeg` / :func:`load_camera_jpeg`, which add a cheaper decode to the same crop and resize:
when the target is at most half the (cropped) source in both axes, libjpeg decodes at 1/2, 1/4 or 1/8 scale
(``Image.draft``). For Bench2Drive's 1600x900 frames and the default 256x900 size no reduction is possible
(900 > 1600 / 2), so training and closed-loop inputs go through identical arithmetic.

``crop`` is a pixel box ``(top, bottom, left, right)`` in source-frame coordinates (rows ``top:bottom``,
columns ``left:right``), applied before the resize. Default: no crop, the whole frame is resized. For
reference, Bench2DriveZoo's TCP does not crop its front camera alone: it stitches ``front_left[:, :1400]``,
``front[:, 200:1400]`` and ``front_right[:, 200:]`` and resizes that panorama to 256x900 (torch bilinear); the
front part of that is ``crop=(0, 900, 200, 1400)`` here.

Camera ``tcp_three`` (:data:`CAMERA_SETS`) is that three-camera input, built as Bench2DriveZoo's training
loader builds it (branch ``tcp/admlp``, ``TCP/data.py``, ``CARLA_Data.__getitem__``): the three JPEGs on disk are
decoded at full size (no re-encode: they are the dataset's quality-20 JPEGs already), :func:`stitch_tcp_three`
cuts ``left[:, :1400]``, ``front[:, 200:1400]``, ``right[:, 200:]`` (as fractions of the frame width, so 1600-px
frames get exactly TCP's columns) and places left, front and right side by side (4000x900 for Bench2Drive's
frames), and :func:`resize_tcp_panorama` resizes that with torch's
``interpolate(mode="bilinear", align_corners=False)`` (no antialias) of the float image to ``image_size``
(256x900 = TCP's input) and casts back with ``.byte()`` (truncation, not rounding). :func:`prepare_tcp_three` is
the whole chain; the CARLA agent (``moedrive.agents.sensors.tcp_three_image``) runs the same
:func:`stitch_tcp_three` and :func:`resize_tcp_panorama` after its per-camera JPEG round trip (the Zoo agent's
``tick`` step that stands in for the dataset's encoding). Unlike the front camera, this resize is not PIL's
antialiased bilinear: the pixels are the ones TCP's checkpoints were trained on and are driven with.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image

from moedrive.data.bench2drive.errors import CorruptJpegError

if TYPE_CHECKING:  # torch imported where used (to_chw_tensor, the tcp_three resize): indexing runs without it
    import torch

Crop = tuple[int, int, int, int]
TCP_THREE = ("rgb_front_left", "rgb_front", "rgb_front_right")
"""Bench2Drive's camera folders of TCP's three-camera input, left to right."""
CAMERA_SETS: dict[str, tuple[str, ...]] = {"tcp_three": TCP_THREE}
"""Camera options that combine several camera folders; any other ``camera`` is one folder's name."""
_TCP_COLUMNS = ((0, 1400), (200, 1400), (200, 1600))  # TCP's columns of 1600-px left, front, right frames
_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"


def check_crop(crop: Sequence[int] | None, width: int, height: int) -> Crop | None:
    """Validate a ``(top, bottom, left, right)`` crop box against a ``width x height`` frame."""
    if crop is None:
        return None
    if len(crop) != 4:
        raise ValueError(f"crop must be (top, bottom, left, right), got {list(crop)!r}")
    top, bottom, left, right = (int(v) for v in crop)
    if not (0 <= top < bottom <= height and 0 <= left < right <= width):
        raise ValueError(f"crop (top, bottom, left, right) = {crop!r} does not fit a {width}x{height} frame")
    return top, bottom, left, right


def _finish(
    image: Image.Image, image_size: Sequence[int], box: tuple[int, int, int, int] | None
) -> Image.Image:
    if image.mode != "RGB":
        image = image.convert("RGB")
    if box is not None:
        image = image.crop(box)  # PIL box: (left, upper, right, lower)
    height, width = int(image_size[0]), int(image_size[1])
    if image.size != (width, height):
        image = image.resize((width, height), Image.Resampling.BILINEAR)
    return image


def prepare_camera(
    image: np.ndarray | Image.Image, image_size: Sequence[int], crop: Sequence[int] | None = None
) -> np.ndarray:
    """Crop and resize one RGB camera frame to the model input.

    Args:
        image: ``uint8 [H, W, 3]`` RGB array or a PIL image. CARLA delivers BGRA: convert it first
            (``bgra[..., 2::-1]``); a 4-channel array is refused rather than guessed.
        image_size: ``(H, W)`` of the result.
        crop: optional ``(top, bottom, left, right)`` pixel box in ``image`` coordinates.

    Returns:
        ``uint8 [H, W, 3]`` RGB (read-only when it comes from PIL).
    """
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(
                f"camera frame must be uint8 [H, W, 3] RGB, got {image.dtype} {list(image.shape)} "
                "(convert CARLA's BGRA with image[..., 2::-1])"
            )
        image = Image.fromarray(np.ascontiguousarray(image))
    box = check_crop(crop, *image.size)
    return np.asarray(_finish(image, image_size, None if box is None else (box[2], box[0], box[3], box[1])))


MAX_FRAME_PIXELS = 1 << 26
"""The largest camera frame accepted (67 MP, e.g. 8192x8192; Bench2Drive's are 1600x900): a header claiming more
is refused before anything is decoded (a 30000x20000 header would make the decoder allocate 1.8 GB)."""
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame; not DHT, JPG, DAC


def jpeg_header_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a JPEG's start-of-frame segment, read from the bytes alone (``None`` when no
    such segment comes before the first scan)."""
    i = 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in _SOF_MARKERS and i + 9 <= len(data):
            return int.from_bytes(data[i + 7 : i + 9], "big"), int.from_bytes(data[i + 5 : i + 7], "big")
        if marker == 0xDA:  # start of scan: no frame header before it
            return None
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return None


def _open_jpeg(data: bytes) -> Image.Image:
    """Parse a JPEG header after checking its start/end markers (catches truncation even if
    ``ImageFile.LOAD_TRUNCATED_IMAGES`` was switched on elsewhere) and its dimensions
    (:data:`MAX_FRAME_PIXELS`, checked before PIL sees the file)."""
    if not data.startswith(_JPEG_SOI):
        raise CorruptJpegError("not a JPEG (no start-of-image marker)")
    if _JPEG_EOI not in data[-64:]:
        raise CorruptJpegError("truncated JPEG (no end-of-image marker)")
    size = jpeg_header_size(data)
    if size is not None and size[0] * size[1] > MAX_FRAME_PIXELS:
        raise CorruptJpegError(
            f"frame header says {size[0]}x{size[1]} pixels, more than the {MAX_FRAME_PIXELS}-pixel limit "
            "(not decoded)"
        )
    try:
        image = Image.open(io.BytesIO(data))
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise CorruptJpegError(f"cannot read JPEG header: {exc}") from exc
    if image.size[0] * image.size[1] > MAX_FRAME_PIXELS:  # a header our parser did not find
        raise CorruptJpegError(
            f"frame is {image.size[0]}x{image.size[1]} pixels, more than the {MAX_FRAME_PIXELS}-pixel limit"
        )
    if image.format != "JPEG":
        raise CorruptJpegError(f"not a JPEG ({image.format})")
    return image


def _decode(image: Image.Image) -> None:
    try:
        image.load()
    except (OSError, ValueError, SyntaxError) as exc:  # PIL: "image file is truncated", "broken data stream"
        raise CorruptJpegError(f"cannot decode JPEG: {exc}") from exc


def _read(path: str | os.PathLike[str]) -> bytes:
    with open(path, "rb") as f:
        return f.read()


def check_jpeg(path: str | os.PathLike[str]) -> tuple[int, int]:
    """Decode a whole JPEG at 1/8 scale (cheap, but every entropy-coded byte is read) and return its
    ``(width, height)``.

    Raises:
        CorruptJpegError: not a complete, decodable JPEG (the message names the path).
    """
    try:
        image = _open_jpeg(_read(path))
        size = image.size
        image.draft("RGB", (1, 1))  # draft never goes below the requested size: this picks libjpeg's 1/8
        _decode(image)
    except CorruptJpegError as exc:
        raise CorruptJpegError(f"{os.fspath(path)}: {exc}") from exc
    return size


def open_camera_jpeg(
    path: str | os.PathLike[str], image_size: Sequence[int], crop: Sequence[int] | None = None
) -> Image.Image:
    """Read one camera JPEG, decoded at reduced scale when possible, cropped and resized (a PIL RGB image).

    Raises:
        CorruptJpegError: the file is not a complete, decodable JPEG (the message names the path).
    """
    try:
        image = _open_jpeg(_read(path))
        width, height = image.size
        box = check_crop(crop, width, height)
        crop_w, crop_h = (width, height) if box is None else (box[3] - box[2], box[1] - box[0])
        # the smallest full-frame size whose crop still covers image_size; draft keeps at least this size
        image.draft(
            "RGB",
            (math.ceil(width * int(image_size[1]) / crop_w), math.ceil(height * int(image_size[0]) / crop_h)),
        )
        _decode(image)
    except CorruptJpegError as exc:
        raise CorruptJpegError(f"{os.fspath(path)}: {exc}") from exc
    pil_box = None
    if box is not None:
        sx, sy = image.size[0] / width, image.size[1] / height
        top, bottom, left, right = box
        pil_box = (round(left * sx), round(top * sy), round(right * sx), round(bottom * sy))
    return _finish(image, image_size, pil_box)


def load_camera_jpeg(
    path: str | os.PathLike[str], image_size: Sequence[int], crop: Sequence[int] | None = None
) -> np.ndarray:
    """:func:`open_camera_jpeg` as :func:`prepare_camera`'s ``uint8 [H, W, 3]`` array."""
    return np.asarray(open_camera_jpeg(path, image_size, crop))


def chw_array(image: np.ndarray | Image.Image, out: np.ndarray | None = None) -> np.ndarray:
    """``uint8 [3, H, W]`` (contiguous) of an RGB image, written into ``out`` when given.

    A PIL image's bands are packed one at a time by PIL's raw encoder, which costs little more than
    ``np.asarray`` -- numpy's interleaved-to-planar transpose of a 256x900 frame costs about three times that,
    a visible share of the loader's time.
    """
    if isinstance(image, Image.Image):
        if image.mode != "RGB":
            image = image.convert("RGB")
        width, height = image.size
        if out is None:
            out = np.empty((3, height, width), dtype=np.uint8)
        for channel, band in enumerate("RGB"):
            out[channel] = np.frombuffer(image.tobytes("raw", band), dtype=np.uint8).reshape(height, width)
        return out
    planar = np.asarray(image).transpose(2, 0, 1)
    if out is None:
        return np.ascontiguousarray(planar)
    out[...] = planar
    return out


def to_chw_tensor(image: np.ndarray | Image.Image) -> torch.Tensor:
    """``uint8 [H, W, 3]`` array (or PIL RGB image) -> ``uint8 [3, H, W]`` tensor (the sample's ``image``)."""
    import torch

    return torch.from_numpy(chw_array(image))


def camera_folders(camera: str) -> tuple[str, ...]:
    """The ``camera/`` sub-folders a ``camera`` option reads (``tcp_three``: left, front, right)."""
    return CAMERA_SETS.get(camera, (camera,))


def tcp_three_columns(width: int) -> tuple[tuple[int, int], ...]:
    """TCP's ``(start, stop)`` columns of the left, front and right frames, scaled to ``width``."""
    return tuple((round(a * width / 1600), round(b * width / 1600)) for a, b in _TCP_COLUMNS)


def stitch_tcp_three(left: np.ndarray, front: np.ndarray, right: np.ndarray) -> np.ndarray:
    """TCP's panorama: ``left[:, :1400]``, ``front[:, 200:1400]``, ``right[:, 200:]`` side by side (for
    1600-px frames; other widths cut the same fractions). All three must be ``uint8 [H, W, 3]`` of one
    size."""
    frames = [np.asarray(f) for f in (left, front, right)]
    shapes = {f.shape for f in frames}
    if len(shapes) != 1 or frames[0].ndim != 3 or frames[0].shape[2] != 3 or frames[0].dtype != np.uint8:
        raise ValueError(
            "tcp_three needs three uint8 [H, W, 3] frames of one size, got "
            + ", ".join(f"{f.dtype} {list(f.shape)}" for f in frames)
        )
    columns = tcp_three_columns(frames[0].shape[1])
    return np.concatenate([f[:, a:b] for f, (a, b) in zip(frames, columns, strict=True)], axis=1)


TCP_THREE_RESIZE = "torch-bilinear-byte"
"""How :func:`resize_tcp_panorama` resizes (recorded in a ``tcp_three`` frame cache's metadata, so a cache written
with another resize is not reused)."""


def resize_tcp_panorama(
    panorama: np.ndarray, image_size: Sequence[int], crop: Sequence[int] | None = None
) -> np.ndarray:
    """TCP's resize of its panorama: the optional ``crop`` (``(top, bottom, left, right)`` in panorama
    coordinates; TCP has none), then ``torch.nn.functional.interpolate(bilinear, align_corners=False)`` of the
    float ``[1, 3, H, W]`` image to ``image_size`` and the ``.byte()`` cast. Returns ``uint8 [H, W, 3]``."""
    import torch

    panorama = np.asarray(panorama)
    if panorama.dtype != np.uint8 or panorama.ndim != 3 or panorama.shape[2] != 3:
        raise ValueError(
            f"tcp_three panorama must be uint8 [H, W, 3], got {panorama.dtype} {list(panorama.shape)}"
        )
    box = check_crop(crop, panorama.shape[1], panorama.shape[0])
    if box is not None:
        panorama = panorama[box[0] : box[1], box[2] : box[3]]
    # the Zoo's tensor layout exactly (HWC array -> permuted NCHW view -> float), so the kernel is the same one
    x = torch.from_numpy(np.ascontiguousarray(panorama)).permute(2, 0, 1).unsqueeze(0).float()
    x = torch.nn.functional.interpolate(
        x, size=(int(image_size[0]), int(image_size[1])), mode="bilinear", align_corners=False
    )
    return x.squeeze(0).permute(1, 2, 0).byte().numpy()


def prepare_tcp_three(
    left: np.ndarray,
    front: np.ndarray,
    right: np.ndarray,
    image_size: Sequence[int],
    crop: Sequence[int] | None = None,
) -> np.ndarray:
    """The ``tcp_three`` training image from the three decoded camera frames (``uint8 [H, W, 3]`` RGB, as on
    disk): :func:`stitch_tcp_three` then :func:`resize_tcp_panorama` (``crop`` is in panorama coordinates)."""
    return resize_tcp_panorama(stitch_tcp_three(left, front, right), image_size, crop)


def camera_resize(camera: str) -> str | None:
    """The non-default resize a ``camera`` option uses (:data:`TCP_THREE_RESIZE` for ``tcp_three``), ``None``
    for PIL's bilinear (:func:`prepare_camera`)."""
    return TCP_THREE_RESIZE if camera == "tcp_three" else None


def _decode_full(path: str | os.PathLike[str]) -> np.ndarray:
    try:
        image = _open_jpeg(_read(path))
        _decode(image)
    except CorruptJpegError as exc:
        raise CorruptJpegError(f"{os.fspath(path)}: {exc}") from exc
    return np.asarray(image.convert("RGB") if image.mode != "RGB" else image)


def open_camera_frames(
    paths: Sequence[str | os.PathLike[str]], image_size: Sequence[int], crop: Sequence[int] | None = None
) -> Image.Image | np.ndarray:
    """The model input of one sample from its camera file(s): one path is :func:`open_camera_jpeg` (a PIL
    image); three (left, front, right) are decoded in full and go through :func:`prepare_tcp_three` (an
    ``uint8 [H, W, 3]`` array).

    Raises:
        CorruptJpegError: a file is not a complete, decodable JPEG (the message names it).
        ValueError: three frames of different sizes, or a crop that does not fit.
    """
    if len(paths) == 1:
        return open_camera_jpeg(paths[0], image_size, crop)
    if len(paths) != 3:
        raise ValueError(f"a sample has one camera or three (left, front, right), got {len(paths)}")
    left, front, right = (_decode_full(p) for p in paths)
    try:
        return prepare_tcp_three(left, front, right, image_size, crop)
    except ValueError as exc:
        raise ValueError(f"{os.fspath(paths[1])} and its side cameras: {exc}") from None
