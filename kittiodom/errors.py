"""User-facing errors.

Anything raised as :class:`KittiodomError` is shown by the CLI as one line
(``error: <message>``) with exit code 2; messages name the file (and line) at fault.
"""


class KittiodomError(Exception):
    """An error caused by the user's input or environment, not by a bug."""


class InputError(KittiodomError):
    """A file or argument that cannot be used as given."""

    def __init__(self, message: str, path: object | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line
