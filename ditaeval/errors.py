"""The one error type users see.

Every expected failure (bad input, missing file, unknown scene, busy port...) raises
``DitaevalError`` with a single-line message that says what is wrong and what to do.
The CLI prints it on stderr and exits with code 2, without a traceback.
"""


class DitaevalError(Exception):
    """An expected, user-facing failure. ``str(err)`` is one line."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
