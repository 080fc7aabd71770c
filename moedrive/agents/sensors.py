"""The agent's sensors: the cameras it registers for each ``data.dataset.camera``, and how it reads CARLA's data.

``rgb_front``: one front camera; ``tcp_three``: Bench2DriveZoo's TCP agent's three cameras and its image
(:func:`tcp_three_image`). CARLA's frames are BGRA; the GNSS, IMU and speedometer entries are read as the
leaderboard passes them (``input_data[sensor_id] = (frame, data)``).
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
from PIL import Image

CAMERA_ID = "rgb_front"
TCP_FRONT, TCP_LEFT, TCP_RIGHT = "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT"
IMU_ID = "imu"
GPS_ID = "gps"
SPEED_ID = "speed"


def _camera(sensor_id: str, x: float, y: float, yaw: float) -> dict[str, Any]:
    return {
        "type": "sensor.camera.rgb",
        "x": x, "y": y, "z": 1.60, "roll": 0.0, "pitch": 0.0, "yaw": yaw,
        "width": 1600, "height": 900, "fov": 70,
        "id": sensor_id,
    }  # fmt: skip


CAMERA_SENSORS: dict[str, list[dict[str, Any]]] = {
    "rgb_front": [_camera(CAMERA_ID, 0.80, 0.0, 0.0)],
    "tcp_three": [  # Bench2DriveZoo team_code/tcp_b2d_agent.py's sensors()
        _camera(TCP_FRONT, 0.80, 0.0, 0.0),
        _camera(TCP_LEFT, 0.27, -0.55, -55.0),
        _camera(TCP_RIGHT, 0.27, 0.55, 55.0),
    ],
}
"""The camera sensors the agent registers for each ``data.dataset.camera`` option it can provide."""
DEFAULT_CAMERA = "rgb_front"
"""The camera of a checkpoint that records none (synthetic or simulator data: one front camera)."""


class SensorDataError(ValueError):
    """Sensor input the agent cannot use; the message names the sensor id."""


def _check_bgra(image: Any, sensor_id: str) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] not in (3, 4):
        raise SensorDataError(
            f"camera {sensor_id!r}: expected uint8 [H, W, 4] BGRA, got {image.dtype} {list(image.shape)}"
        )
    return image


def bgra_to_rgb(image: np.ndarray, sensor_id: str = CAMERA_ID) -> np.ndarray:
    """CARLA camera data (``uint8 [H, W, 4]`` BGRA, or BGR) -> ``uint8 [H, W, 3]`` RGB."""
    return np.ascontiguousarray(_check_bgra(image, sensor_id)[..., 2::-1])


def jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """Encode and decode as JPEG (the dataset's frames are quality-20 JPEGs; TCP's agent does the same)."""
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=int(quality))
    buffer.seek(0)
    with Image.open(buffer) as decoded:
        return np.asarray(decoded.convert("RGB"))


def opencv_order_jpeg_roundtrip(rgb: np.ndarray, quality: int) -> np.ndarray:
    """Bench2DriveZoo's TCP agent's re-encoding: ``cv2.imencode('.jpg', rgb)`` + ``cv2.imdecode`` of an RGB
    array. OpenCV reads the array's channels as B, G, R (so the colour conversion and chroma subsampling see the
    channels swapped) and returns them in the same order; with PIL that is the JPEG round trip of the
    channel-reversed array, reversed back. (libjpeg in both, same quantisation tables, 4:2:0, integer DCT.)"""
    return np.ascontiguousarray(jpeg_roundtrip(np.ascontiguousarray(rgb[..., ::-1]), quality)[..., ::-1])


def tcp_three_image(
    front: np.ndarray,
    left: np.ndarray,
    right: np.ndarray,
    image_size: tuple[int, int] = (256, 900),
    jpeg_quality: int | None = 20,
    crop: tuple[int, int, int, int] | None = None,
) -> np.ndarray:
    """Bench2DriveZoo's TCP agent's image (``TCPAgent.tick``'s ``rgb``) from three CARLA BGRA frames.

    Each frame: BGR -> RGB, JPEG round trip at ``jpeg_quality`` in OpenCV's channel order
    (:func:`opencv_order_jpeg_roundtrip`; None skips it); then ``left[:, :1400]``, ``front[:, 200:1400]``,
    ``right[:, 200:]`` side by side (:func:`moedrive.data.bench2drive.camera.stitch_tcp_three`), then the
    training loader's resize (:func:`moedrive.data.bench2drive.camera.resize_tcp_panorama`): the optional
    ``crop`` (panorama coordinates), ``torch.nn.functional.interpolate(bilinear, align_corners=False)`` of the
    float image to ``image_size`` and the ``.byte()`` cast (truncation). Returns ``uint8 [H, W, 3]`` RGB.
    """
    from moedrive.data.bench2drive.camera import resize_tcp_panorama, stitch_tcp_three

    frames = []
    for frame, sensor_id in ((left, TCP_LEFT), (front, TCP_FRONT), (right, TCP_RIGHT)):
        rgb = bgra_to_rgb(frame, sensor_id)
        if jpeg_quality is not None:
            rgb = opencv_order_jpeg_roundtrip(rgb, jpeg_quality)
        frames.append(rgb)
    try:
        panorama = stitch_tcp_three(*frames)
    except ValueError as exc:
        raise SensorDataError(f"cameras {[TCP_LEFT, TCP_FRONT, TCP_RIGHT]}: {exc}") from None
    return resize_tcp_panorama(panorama, image_size, crop)


def sensor_data(input_data: dict[str, Any], sensor_id: str) -> Any:
    try:
        entry = input_data[sensor_id]
    except KeyError:
        raise SensorDataError(
            f"sensor {sensor_id!r} missing from input_data (have {sorted(input_data)})"
        ) from None
    if not isinstance(entry, tuple | list) or len(entry) != 2:
        raise SensorDataError(f"sensor {sensor_id!r}: expected (frame, data), got {type(entry).__name__}")
    return entry[1]


def world_xy(transform: Any) -> tuple[float, float]:
    location = getattr(transform, "location", None)
    if location is not None:
        return float(location.x), float(location.y)
    return float(transform[0]), float(transform[1])


def gps_latlon(entry: Any) -> tuple[float, float]:
    if isinstance(entry, dict):
        return float(entry["lat"]), float(entry["lon"])
    return float(entry[0]), float(entry[1])
