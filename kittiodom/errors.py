"""User-facing errors.

Anything raised as :class:`KittiodomError` is shown by the CLI as one line
(``error: <message>``) with exit code 2; messages name the file (and line) at fault.
:func:`interrupted`, :func:`missing_dependency` and :func:`clean_message` let the CLI and the
estimator runner tell a Ctrl-C, a missing package and a library's raw error text apart from a bug.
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


def interrupted(exc: BaseException | None) -> bool:
    """Whether ``exc`` is a Ctrl-C or was caused by one: pybind11 turns a ``KeyboardInterrupt`` raised
    while a compiled module initializes (Open3D, kiss-icp) into ``ImportError("initialization failed")``."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _requirements() -> dict[str, tuple[str, str | None]]:
    """``{module name: (requirement, extra or None)}`` of kittiodom's declared dependencies (its metadata)."""
    import re
    from importlib.metadata import PackageNotFoundError, requires

    try:
        declared = requires("kittiodom") or []
    except PackageNotFoundError:
        return {}
    found: dict[str, tuple[str, str | None]] = {}
    for line in declared:
        spec, _, marker = line.partition(";")
        name = re.match(r"[A-Za-z0-9._-]+", spec.strip())
        extra = re.search(r"""extra\s*==\s*["']([^"']+)["']""", marker)
        if name:
            module = re.sub(r"[-.]+", "_", name.group(0)).lower()
            if module not in found or (found[module][1] is not None and extra is None):  # base before extras
                found[module] = (spec.strip(), extra.group(1) if extra else None)
    return found


def missing_dependency(exc: ImportError) -> str | None:
    """One line for an import of a package kittiodom declares that failed (missing or broken), naming
    the package and the command that installs it; ``None`` for any other import error (a bug, a plugin)."""
    name = (exc.name or "").split(".")[0]
    known = _requirements().get(name.lower())
    if not name or known is None:
        return None
    requirement, extra = known
    install = f"pip install 'kittiodom[{extra}]'" if extra else f"pip install '{requirement}'"
    reason = " ".join(str(exc).split()) or f"No module named {name!r}"
    return f"cannot import {name} ({reason}): kittiodom needs it; install it with {install}"


def clean_message(text: str) -> str:
    """A library's error text as one readable line: no terminal colour codes, Open3D's
    ``[Open3D Error] (signature) file:line:`` prefix and pybind11's list of overloads left out."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", text)
    text = re.sub(r"\[Open3D (?:Error|WARNING)\] (?:\(.*?\) )?\S+:\d+: ", "Open3D: ", text)
    pybind = re.search(r"incompatible (?:constructor|function) arguments.*?Invoked with:\s*(.*)", text, re.S)
    if pybind:
        text = (f"a value is outside what the library accepts (too large for its integer or float type?); "
                f"called with {' '.join(pybind.group(1).split())[:200]}")
    return " ".join(text.split())
