"""The Foxglove/Lichtblick layout of a run (``layout.json``): a 3D panel, an Image panel per camera, plots."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mvcap.files import atomic_write_text
from mvcap.formats.foxglove import CAMERAS_SCENE_TOPIC, VizError, annotations_topic, foxglove_frame_id
from mvcap.formats.session import WORLD_FRAME
from mvcap.viz.scene import HAND_SCENE_TOPIC

__all__ = [
    "foxglove_layout",
    "save_foxglove_layout",
]


def _title(title: str) -> dict[str, str]:
    # Foxglove and Lichtblick keep a user-set panel title under different keys; each ignores the other's.
    return {"foxglovePanelTitle": title, "lichtblickPanelTitle": title}


def _three_d_panel() -> dict[str, Any]:
    return {
        **_title("hand 3D"),
        "cameraState": {
            "distance": 1.6,
            "perspective": True,
            "phi": 55,
            "target": [0, 0, 0.25],
            "targetOffset": [0, 0, 0],
            "targetOrientation": [0, 0, 0, 1],
            "thetaOffset": 45,
            "fovy": 45,
            "near": 0.01,
            "far": 100,
        },
        "followMode": "follow-pose",
        "followTf": WORLD_FRAME,
        "scene": {"transforms": {"showLabel": True, "labelSize": 0.02, "axisScale": 0.1}},
        "transforms": {},
        "topics": {HAND_SCENE_TOPIC: {"visible": True}, CAMERAS_SCENE_TOPIC: {"visible": True}},
        "layers": {
            "grid": {
                "layerId": "foxglove.Grid",
                "instanceId": "grid",
                "label": "Grid (10 cm)",
                "visible": True,
                "frameId": WORLD_FRAME,
                "size": 1,
                "divisions": 10,
                "order": 1,
            }
        },
        "publish": {
            "type": "point",
            "poseTopic": "/move_base_simple/goal",
            "pointTopic": "/clicked_point",
            "poseEstimateTopic": "/initialpose",
            "poseEstimateXDeviation": 0.5,
            "poseEstimateYDeviation": 0.5,
            "poseEstimateThetaDeviation": 0.26179939,
        },
        "imageMode": {},
    }


def _image_panel(camera: str) -> dict[str, Any]:
    return {
        **_title(camera),
        "cameraState": {},
        "followMode": "follow-pose",
        "scene": {},
        "transforms": {},
        "topics": {},
        "layers": {},
        "publish": {},
        "imageMode": {
            "imageTopic": f"/{camera}/image",
            "calibrationTopic": f"/{camera}/calibration",
            "annotations": {annotations_topic(camera): {"visible": True}},
            "synchronize": False,
            "rotation": 0,
            "flipHorizontal": False,
            "flipVertical": False,
        },
    }


def _plot_path(value: str, label: str) -> dict[str, Any]:
    return {"value": value, "label": label, "enabled": True, "timestampMethod": "receiveTime"}


def _split(direction: str, first: Any, second: Any, percentage: float) -> dict[str, Any]:
    return {"direction": direction, "first": first, "second": second, "splitPercentage": percentage}


def _tiles(panel_ids: list[str]) -> Any:
    """A near-square grid of panels as a binary split tree (rows of columns)."""
    if len(panel_ids) == 1:
        return panel_ids[0]
    columns = int(np.ceil(np.sqrt(len(panel_ids))))
    rows = [panel_ids[start : start + columns] for start in range(0, len(panel_ids), columns)]

    def chain(items: list[Any], direction: str) -> Any:
        node = items[-1]
        for position in range(len(items) - 2, -1, -1):
            node = _split(direction, items[position], node, round(100 / (len(items) - position), 3))
        return node

    return chain([chain(row, "row") for row in rows], "column")


def foxglove_layout(cameras: Sequence[str] = ("cam0", "cam1", "cam2", "cam3")) -> dict[str, Any]:
    """A Foxglove / Lichtblick layout for runs, as the JSON document "Import layout from file" reads.

    Parameters
    ----------
    cameras : sequence of str
        Camera names; one Image panel each.

    Returns
    -------
    layout : dict
        ``configById`` (panel id ``<type>!<name>`` -> panel config), ``globalVariables``, ``userNodes``,
        ``playbackConfig`` and ``layout`` (the split tree): a 3D panel following ``world`` with
        ``/hand/scene`` and ``/cameras/scene`` (``/tf`` is always used), an Image panel per camera
        (``/<cam>/image`` with ``/<cam>/calibration`` and ``/<cam>/annotations``), a Plot of
        ``/metrics`` (``reproj_err_px``, ``n_inliers``, ``error_mm``, ``mpjpe_mm``) and a Raw Messages
        panel on ``/solve/state``. ``docs/foxglove-layout.json`` is this for cam0..cam3.

    Raises
    ------
    VizError
        For no cameras, an empty or duplicate name.
    """
    names = [foxglove_frame_id(name, "camera name") for name in cameras]
    if not names or len(set(names)) != len(names):
        raise VizError(f"cameras must be one or more distinct names, got {names}")
    plot = {
        **_title("metrics"),
        "paths": [
            _plot_path("/metrics.reproj_err_px", "reprojection error [px]"),
            _plot_path("/metrics.n_inliers", "inliers"),
            _plot_path("/metrics.error_mm", "fit error [mm]"),
            _plot_path("/metrics.mpjpe_mm", "MPJPE vs truth [mm]"),
        ],
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "showLegend": True,
        "legendDisplay": "floating",
        "showPlotValuesInLegend": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    }
    raw = {
        **_title("solve state"),
        "topicPath": "/solve/state",
        "diffEnabled": False,
        "diffMethod": "custom",
        "diffTopicPath": "",
        "showFullMessageForDiff": False,
    }
    config: dict[str, Any] = {"3D!hand": _three_d_panel()}
    image_ids = []
    for name in names:
        panel_id = f"Image!{name}"
        config[panel_id] = _image_panel(name)
        image_ids.append(panel_id)
    config["Plot!metrics"] = plot
    config["RawMessages!state"] = raw
    left = _split("column", "3D!hand", _split("row", "Plot!metrics", "RawMessages!state", 60), 62)
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": _split("row", left, _tiles(image_ids), 50),
    }


def save_foxglove_layout(path: str | Path, cameras: Sequence[str] = ("cam0", "cam1", "cam2", "cam3")) -> None:
    """Write :func:`foxglove_layout` as indented JSON (atomically), e.g. beside a ``run.mcap``."""
    text = json.dumps(foxglove_layout(cameras), indent=2) + "\n"
    atomic_write_text(path, text)


