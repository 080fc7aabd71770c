"""Generated Bench2Drive-format clips for the data-path benchmarks, with camera frames that compress like photos.

The test generator's frames (:func:`moedrive.data.bench2drive.generator.frame_image`) are smooth gradients: a JPEG
of them is a few kB, which would make any cache format look large next to it and any decoder look fast. The
benchmark overwrites every camera JPEG with a textured frame instead: large smooth regions (sky, road), mid-scale
structure (buildings, vegetation) and a little pixel noise, shifted from frame to frame as a moving camera would,
saved at :data:`SOURCE_QUALITY`. Their bytes per pixel are in the range of real driving frames; docs/performance.md
states the measured source bytes next to every cache figure.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

SOURCE_QUALITY = 90
"""JPEG quality of the generated source frames."""


def _upsampled_noise(
    rng: np.random.Generator, shape: tuple[int, int], factor: int, amplitude: float
) -> np.ndarray:
    h, w = max(2, shape[0] // factor), max(2, shape[1] // factor)
    small = amplitude * rng.standard_normal((h, w, 3), dtype=np.float32)
    channels = [
        np.asarray(Image.fromarray(small[..., c]).resize((shape[1], shape[0]), Image.Resampling.BICUBIC))
        for c in range(3)
    ]
    return np.stack(channels, axis=-1)


def textured_strip(seed: int, height: int, width: int) -> np.ndarray:
    """A ``uint8 [height, width, 3]`` panorama that frames are cut from (wider than one frame)."""
    rng = np.random.default_rng(seed)
    yy = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None, None]
    image = 150.0 - 60.0 * yy + np.array([0.0, 5.0, 20.0], np.float32)  # sky to road
    image = image + _upsampled_noise(rng, (height, width), 64, 40.0)
    image += _upsampled_noise(rng, (height, width), 8, 18.0)
    image += _upsampled_noise(rng, (height, width), 2, 6.0)
    image += 2.0 * rng.standard_normal(image.shape, dtype=np.float32)  # sensor noise
    return np.clip(image, 0, 255).astype(np.uint8)


def textured_frame(strip: np.ndarray, frame: int, width: int) -> np.ndarray:
    """Frame ``frame`` of a drive along ``strip``: a window moving 8 px a frame."""
    offset = (8 * frame) % max(1, strip.shape[1] - width)
    return np.ascontiguousarray(strip[:, offset : offset + width])


def write_textured_clips(
    root: str | os.PathLike[str],
    names: Sequence[str],
    n_frames: int,
    image_size: tuple[int, int],
    *,
    seed: int = 0,
    quality: int = SOURCE_QUALITY,
) -> int:
    """Write ``names`` as generated clips of ``n_frames`` (``n_frames - 26`` samples each) whose sample-frame JPEGs
    are textured ``image_size`` frames; returns the total bytes of those JPEGs."""
    from moedrive.data.bench2drive.clips import CAMERA_DIR
    from moedrive.data.bench2drive.generator import write_dataset

    samples = n_frames - 26
    write_dataset(root, names, link=False, n_frames=n_frames, image_size=(8, 8), image_frames=range(samples))
    height, width = image_size
    total = 0
    for k, name in enumerate(names):
        strip = textured_strip(seed + k, height, width + 8 * samples + 8)
        for frame in range(samples):
            path = Path(root) / name / CAMERA_DIR / "rgb_front" / f"{frame:05d}.jpg"
            Image.fromarray(textured_frame(strip, frame, width)).save(path, "JPEG", quality=quality)
            total += path.stat().st_size
    return total
