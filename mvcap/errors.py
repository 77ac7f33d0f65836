"""The one exception type the CLI turns into a clear one-line message and exit code 2."""

from __future__ import annotations

__all__ = ["MvcapError"]


class MvcapError(Exception):
    """A user-facing problem with an input (file, option, value).

    The message is one line that names the file or option and says what is wrong; the CLI prints
    ``mvcap: error: <message>`` and exits with code 2, without a traceback.
    """
