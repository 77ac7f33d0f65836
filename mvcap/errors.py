"""The one exception type the CLI turns into a clear one-line message and exit code 2."""

from __future__ import annotations

__all__ = ["MAX_VALUE_CHARS", "MvcapError", "shorten"]


class MvcapError(Exception):
    """A user-facing problem with an input (file, option, value).

    The message is one line that names the file or option and says what is wrong; the CLI prints
    ``mvcap: error: <message>`` and exits with code 2, without a traceback.
    """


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
