"""The one exception type the CLI turns into a clear one-line message and exit code 2."""

from __future__ import annotations

__all__ = ["MAX_VALUE_CHARS", "MvcapError", "opencv_reason", "shorten"]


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


#: Longest rendering of a user's value in an error message: a message stays one readable line.
MAX_VALUE_CHARS = 200


def shorten(value: object, limit: int = MAX_VALUE_CHARS, *, repr_: bool = True) -> str:
    """A user's value for an error message: its ``repr`` (or ``str``), cut in the middle to ``limit`` characters.

    Examples
    --------
    >>> shorten("abc")
    "'abc'"
    >>> len(shorten(list(range(10**5))))
    200
    """
    try:
        rendered = repr(value) if repr_ else str(value)
    except Exception:  # a repr that fails (e.g. an int beyond the digit limit) still gives a message
        rendered = f"<{type(value).__name__}>"
    rendered = " ".join(rendered.splitlines())
    if len(rendered) <= limit:
        return rendered
    cut = f" ... ({len(rendered)} characters) ... "
    keep = max(limit - len(cut), 2)
    return rendered[: keep - keep // 2] + cut + rendered[len(rendered) - keep // 2:]
