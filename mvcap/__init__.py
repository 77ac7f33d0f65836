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

import itertools
import signal
import sys

#: Signals that arrived while the ``mvcap`` command loads its modules; the CLI's main then exits 130 before any
#: work. Installed here, the first of mvcap's code to run, so the window without a handler is only the
#: interpreter's own start-up (run as the command only: importing mvcap elsewhere leaves signals alone).
EARLY_SIGNALS: list[int] = []


def early_signal(signum: int, frame: object) -> None:
    EARLY_SIGNALS.append(signum)


def _run_as_command() -> bool:
    arguments = getattr(sys, "orig_argv", sys.argv)  # python -m mvcap.cli: sys.argv[0] is "-m" while importing
    as_module = any(a == "-m" and b in ("mvcap", "mvcap.cli") for a, b in itertools.pairwise(arguments))
    return as_module or sys.argv[0].rsplit("/", 1)[-1] == "mvcap"


if _run_as_command():
    for _signum in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(_signum) is not signal.SIG_IGN:  # ignored (a background job): stays ignored
            signal.signal(_signum, early_signal)

import importlib  # noqa: E402 (after the early signal handlers, on purpose)
import os  # noqa: E402
from importlib.metadata import PackageNotFoundError, version  # noqa: E402
from typing import Any  # noqa: E402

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
