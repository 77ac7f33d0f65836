"""mvcap: articulated hand motion capture from a calibrated multi-camera rig.

The entry points a notebook needs, importable from here (each loads its layer on first use, so ``import mvcap``
and the CLI start fast)::

    from mvcap import Session, load_rig, load_pipeline, process_session, calibrate_boards
    from mvcap import HandModel, forward_kinematics

The layers, bottom to top (docs/architecture.md): the basics (:mod:`mvcap.errors`, :mod:`mvcap.files`,
:mod:`mvcap.progress`, :mod:`mvcap.validate`), :mod:`mvcap.geometry`, :mod:`mvcap.hand`, :mod:`mvcap.formats`,
then :mod:`mvcap.calibration`, :mod:`mvcap.detection` and :mod:`mvcap.viz`, then :mod:`mvcap.sim`,
:mod:`mvcap.pipeline`, and :mod:`mvcap.cli` on top.
"""

from __future__ import annotations

import importlib
import os
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("mvcap")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

# OpenCV reads its decoded-image pixel limit once, when cv2 is imported: make it mvcap's (files.MAX_IMAGE_PIXELS,
# tests/test_limits.py checks they agree) so that formats whose headers mvcap does not parse (TIFF, WebP, ...)
# are bounded too (docs/limits.md). A number the user set wins; an empty or other value, which makes OpenCV abort
# at import, is replaced.
if not os.environ.get("OPENCV_IO_MAX_IMAGE_PIXELS", "").strip().isdigit():  # unset, or a value OpenCV would abort on
    os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = str(2**25)

#: Public name -> the module that defines it.
_ENTRY_POINTS = {
    "Session": "mvcap.formats.session",
    "load_rig": "mvcap.formats.rig_io",
    "save_rig": "mvcap.formats.rig_io",
    "Rig": "mvcap.geometry.camera",
    "Camera": "mvcap.geometry.camera",
    "load_pipeline": "mvcap.pipeline.definition",
    "with_overrides": "mvcap.pipeline.definition",
    "process_session": "mvcap.pipeline.runner",
    "replay_run": "mvcap.pipeline.replay",
    "calibrate_boards": "mvcap.calibration.calibrate",
    "HandModel": "mvcap.hand.model",
    "forward_kinematics": "mvcap.hand.model",
    "MvcapError": "mvcap.errors",
}

__all__ = ["__version__", *sorted(_ENTRY_POINTS)]


def __getattr__(name: str) -> Any:
    if name in _ENTRY_POINTS:
        return getattr(importlib.import_module(_ENTRY_POINTS[name]), name)
    raise AttributeError(f"module 'mvcap' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
