"""The mock backend's eyes: the ego and the other vehicles found in a top-down highway-env
frame by colour (:func:`analyse_frame`), and the answer the mock gives for them
(:func:`mock_decision`)."""

from __future__ import annotations

import math
from typing import Any

import cv2
import msgspec
import numpy as np

from services.common import weights
from services.style.backends.base import BackendError


#: Vehicle body length in highway-env (``Vehicle.LENGTH``, metres): the ego blob's long side
#: in pixels divided by it gives the render scaling.
VEHICLE_LENGTH_M = 5.0
#: Render scaling used when the ego is not found or measures implausibly (px per metre).
DEFAULT_PX_PER_M = 5.5
#: Other vehicles within this radius of the ego count as "near" (metres, centre to centre).
NEAR_RADIUS_M = 40.0
#: OpenCV hue band (0..180) of the ego's green, RGB(50, 200, 0) ~ hue 52.
_EGO_HUE = (42, 66)
_MIN_SATURATION = 90
_MIN_VALUE = 110


class FrameScene(msgspec.Struct, frozen=True):
    """What the mock sees in a top-down highway-env frame (pixels converted to metres)."""

    ego_found: bool
    px_per_m: float
    n_vehicles: int  # other vehicles in the frame
    n_near: int  # other vehicles within NEAR_RADIUS_M
    nearest_m: float | None  # centre distance to the nearest other vehicle


def analyse_frame(image_jpeg: bytes, px_per_m: float | None = None) -> FrameScene:
    """Find the ego (green) and the other vehicles (any other saturated colour) in a frame.

    highway-env draws the ego RGB(50, 200, 0) and other vehicles yellow RGB(200, 200, 0),
    blue RGB(100, 200, 255) (IDM) or red when crashed, on grey road and white markings.
    ``px_per_m`` overrides the scaling measured from the ego's length.
    """
    frame = cv2.imdecode(np.frombuffer(bytes(image_jpeg), dtype=np.uint8), cv2.IMREAD_COLOR)
    if frame is None:
        raise BackendError("image", "image_jpeg does not decode as an image")
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)  # (H, W, 3) uint8
    hue, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    coloured = (sat >= _MIN_SATURATION) & (val >= _MIN_VALUE)
    green = coloured & (hue >= _EGO_HUE[0]) & (hue <= _EGO_HUE[1])
    kernel = np.ones((3, 3), np.uint8)

    def blobs(mask: np.ndarray) -> list[tuple[np.ndarray, float, int]]:
        """(centroid (2,) px, long side px, area px) of each blob in ``mask``."""
        mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel)
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        found = []
        for i in range(1, n):
            area = int(stats[i, cv2.CC_STAT_AREA])
            if area < 20:
                continue
            x0, y0 = stats[i, cv2.CC_STAT_LEFT], stats[i, cv2.CC_STAT_TOP]
            w0, h0 = stats[i, cv2.CC_STAT_WIDTH], stats[i, cv2.CC_STAT_HEIGHT]
            ys, xs = np.nonzero(labels[y0 : y0 + h0, x0 : x0 + w0] == i)  # within its box
            (_, _), (w, h), _ = cv2.minAreaRect(np.stack([xs, ys], axis=1).astype(np.float32))
            found.append((centroids[i], float(max(w, h)), area))
        return found

    egos = blobs(green)
    others = blobs(coloured & ~green)
    ego = max(egos, key=lambda b: b[2]) if egos else None
    scale = px_per_m
    if scale is None:
        # The body's 1-px black outline hides a pixel at each end, and a rectangle fitted
        # through pixel centres spans one pixel less than the drawn rectangle: +3 px.
        scale = (ego[1] + 3.0) / VEHICLE_LENGTH_M if ego is not None else DEFAULT_PX_PER_M
        if not 1.0 <= scale <= 50.0:
            scale = DEFAULT_PX_PER_M
    min_area = 0.25 * (VEHICLE_LENGTH_M * scale) * (2.0 * scale)  # a quarter of a car
    others = [b for b in others if b[2] >= min_area]
    if ego is None:
        return FrameScene(False, float(scale), len(others), 0, None)
    dists = [float(np.linalg.norm(b[0] - ego[0])) / scale for b in others]
    near = [d for d in dists if d <= NEAR_RADIUS_M]
    return FrameScene(
        ego_found=True,
        px_per_m=float(scale),
        n_vehicles=len(others),
        n_near=len(near),
        nearest_m=min(dists) if dists else None,
    )


def mock_decision(scene: FrameScene) -> dict[str, Any]:
    """The rule the mock answers with (deterministic in the frame).

    risk = max(crowding, proximity) with crowding = n_near / 4 and proximity =
    (30 m - nearest) / 20 m, both clipped to [0, 1]. risk >= 0.5 (or no ego found) ->
    conservative: raise w_coll and w_lon (level I), lower w_speed (level III); else aggressive:
    raise w_speed (level I) and w_dis (level II), more the emptier the road.
    """
    def within(level: str, factor: float) -> float:
        low, high = weights.LEVEL_RANGES[level]
        return round(min(max(factor, low), high), 2)

    if not scene.ego_found:
        return {
            "style": "conservative",
            "adjustments": [{"weight": "w_coll", "level": "I", "factor": within("I", 2.0)}],
            "rationale": "ego vehicle not visible in the frame; staying careful",
        }
    crowding = min(scene.n_near / 4.0, 1.0)
    nearest = math.inf if scene.nearest_m is None else scene.nearest_m
    proximity = min(max((30.0 - nearest) / 20.0, 0.0), 1.0)
    risk = max(crowding, proximity)
    seen = (
        f"{scene.n_near} vehicle{'' if scene.n_near == 1 else 's'} within {NEAR_RADIUS_M:g} m"
        + ("" if scene.nearest_m is None else f", nearest {scene.nearest_m:.0f} m")
    )
    if risk >= 0.5:
        return {
            "style": "conservative",
            "adjustments": [
                {"weight": "w_coll", "level": "I", "factor": within("I", 1.5 + 1.5 * risk)},
                {"weight": "w_lon", "level": "I", "factor": within("I", 1.0 + 1.5 * risk)},
                {"weight": "w_speed", "level": "III", "factor": within("III", 1.2 - 0.9 * risk)},
            ],
            "rationale": f"{seen}: dense or close traffic, keep distance and drive smoothly",
        }
    freedom = 1.0 - 2.0 * risk  # 1 on an empty road, 0 at the threshold
    return {
        "style": "aggressive",
        "adjustments": [
            {"weight": "w_speed", "level": "I", "factor": within("I", 1.5 + 1.5 * freedom)},
            {"weight": "w_dis", "level": "II", "factor": within("II", 1.0 + 0.4 * freedom)},
        ],
        "rationale": f"{seen}: free road, make progress",
    }
