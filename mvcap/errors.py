"""The one exception type the CLI turns into a clear one-line message and exit code 2."""

from __future__ import annotations

__all__ = ["MvcapError", "opencv_reason"]


class MvcapError(Exception):
    """A user-facing problem with an input (file, option, value).

    The message is one line that names the file or option and says what is wrong; the CLI prints
    ``mvcap: error: <message>`` and exits with code 2, without a traceback.
    """


def opencv_reason(exc: BaseException) -> str:
    """The message of a ``cv2.error`` without OpenCV's source file, line and function, on one line.

    ``OpenCV(5.1.0) /io/.../loadsave.cpp:1313: error: (-215:Assertion failed) !buf.empty() in function 'imdecode_'``
    -> ``(-215:Assertion failed) !buf.empty() in function 'imdecode_'``: for the reason in an
    :class:`MvcapError` or a log line when OpenCV rejects a user's data.
    """
    text = " ".join(str(exc).split())
    marker = text.find("error: ")
    return (text[marker + len("error: "):] if marker >= 0 else text) or type(exc).__name__
