"""Atomic writes: write to a temporary name beside the target, then rename.

A reader never sees a half-written file, and an interrupted job leaves only temporary names
(``.NAME.tmp-kittiodom-*``) that the next run ignores or removes.

Ownership of leftovers (one rule for every command, :func:`is_own_leftover`): a run removes a
temporary file or folder only when it proves that kittiodom made it: a file by the tag
:data:`TEMP_TAG` in its name (only :func:`atomic_path` makes such names; a file cannot carry a
marker without changing its content), a staging folder by the marker
(:data:`OUTPUT_MARKER`) that :func:`atomic_dir` writes into it first, a lock file by the line
:func:`output_lock` wrote into it. Anything else of the same pattern (a user's
``.out.tmp-notes``, ``.out.lock``) is left alone.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


TEMP_TAG = "kittiodom"
"""Part of every temporary name kittiodom makes: ``.NAME.tmp-kittiodom-RANDOM`` (files and staging
folders), ``.NAME.old-kittiodom-RANDOM`` (a replaced output on its way out)."""
STAGING_KIND = "staging"
"""The marker ``kind`` of a staging folder of :func:`atomic_dir` (the caller's own marker replaces it)."""


def temp_prefix(name: str, role: str = "tmp") -> str:
    """The start of a temporary name for ``name``: ``.NAME.tmp-kittiodom-`` (``role`` ``tmp`` or ``old``)."""
    return f".{name}.{role}-{TEMP_TAG}-"


def is_own_leftover(path: Path) -> bool:
    """Whether ``path`` is a temporary file or folder that kittiodom made (see the module docstring):
    a plain file named ``.NAME.tmp-kittiodom-*``, or a folder (not a link) named ``.NAME.tmp-*`` or
    ``.NAME.old-*`` that holds a kittiodom marker."""
    if path.is_symlink():
        return False
    if path.is_file():
        return re.fullmatch(rf"\..+\.tmp-{TEMP_TAG}-[^/]+", path.name) is not None
    return path.is_dir() and re.fullmatch(r"\..+\.(tmp|old)-.+", path.name) is not None \
        and output_kind(path) is not None


def remove_leftovers(folder: str | os.PathLike, pattern: str = ".*.tmp-*") -> None:
    """Remove what a killed run left in ``folder`` under names matching ``pattern``, where
    :func:`is_own_leftover` proves it kittiodom's. Only for a caller that holds :func:`output_lock`
    of the output these lie in (so that none is a live run's)."""
    folder = Path(folder)
    if not folder.is_dir():
        return
    for path in folder.glob(pattern):
        if not is_own_leftover(path):
            continue
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path; on success it is renamed onto ``target``, on error removed."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(target.name), dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; results should be readable like any file
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if isinstance(exc, OSError) and exc.filename == str(tmp_path) and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror, str(target)) from exc  # name the file being written
        if isinstance(exc, (OSError, RuntimeError)) and not getattr(exc, "filename", None):
            reason = write_failure(exc, target.parent)
            if reason is not None:
                raise reason from exc
        raise


def write_failure(exc: BaseException, folder: Path) -> OSError | None:
    """An ``OSError`` naming the file for a failed write whose library said less (NumPy's "N requested
    and M written", torch's "unexpected pos"): ``ENOSPC`` when ``folder``'s disk is full; ``None``
    when nothing better can be said."""
    import errno

    try:
        st = os.statvfs(folder)
        full = st.f_bavail * st.f_frsize < 2**20  # what remains is less than one more write of the kind that failed
    except OSError:
        full = False
    if full or getattr(exc, "errno", None) == errno.ENOSPC:
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(folder))
    if isinstance(exc, OSError) and exc.errno is not None:
        return OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(folder))
    return None


def write_text(target: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``target`` atomically."""
    with atomic_path(target) as tmp:
        tmp.write_text(text)


def write_bytes(target: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``target`` atomically."""
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


@contextlib.contextmanager
def atomic_dir(target: str | os.PathLike, remove_stale: bool = False) -> Iterator[Path]:
    """Yield a temporary directory that replaces ``target`` as a whole on success.

    An existing ``target`` is replaced only once the new content is complete; on error the
    temporary directory is removed and ``target`` is left as it was. The temporary directory holds
    a marker of kind :data:`STAGING_KIND` from the start (a caller's :func:`mark_output_dir`
    replaces it; one still there is removed before the rename). With ``remove_stale``
    (for a caller that holds :func:`output_lock` of ``target``, so that no other run is building
    one) the staging folders of a killed run (``.NAME.tmp-*``, ``.NAME.old-*``) are removed first,
    those that prove to be kittiodom's (:func:`is_own_leftover`) only.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    if remove_stale:
        for role in ("tmp", "old"):
            remove_leftovers(target.parent, f".{glob.escape(target.name)}.{role}-*")
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(target.name), dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        mark_output_dir(tmp, STAGING_KIND)
        yield tmp
        if output_kind(tmp) == STAGING_KIND:
            (tmp / OUTPUT_MARKER).unlink()
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=temp_prefix(target.name, "old"), dir=target.parent))
            os.replace(target, old)  # onto the empty folder just made: a name no one else holds
            with contextlib.suppress(OSError):
                mark_output_dir(old, STAGING_KIND)  # provably ours, should a kill leave it behind
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_json(target: str | os.PathLike, obj) -> None:
    """Write ``obj`` as indented JSON atomically, converted by :func:`kittiodom.provenance.jsonable`
    (numpy values → plain Python, NaN and infinities → null)."""
    from kittiodom.provenance import jsonable

    text = json.dumps(jsonable(obj), indent=2, allow_nan=False)
    write_text(target, text + "\n")


def read_json(path: str | os.PathLike, what: str = "JSON") -> dict:
    """Read a JSON object; a missing or malformed file is an :class:`~kittiodom.errors.InputError`."""
    from kittiodom.errors import InputError

    path = Path(path)
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{what} file not found", path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read {what} file ({exc})", path) from None
    if not isinstance(value, dict):
        raise InputError(f"{what} file does not hold a JSON object", path)
    return value


OUTPUT_MARKER = ".kittiodom-output.json"
"""The file every command writes into an output folder it owns: ``{"kind": ..., "version": ...}``."""


def output_kind(path: str | os.PathLike) -> str | None:
    """The ``kind`` recorded by the command that owns folder ``path`` (``None``: not marked)."""
    marker = Path(path) / OUTPUT_MARKER
    try:
        value = json.loads(marker.read_text())
    except (OSError, ValueError):
        return None
    return value.get("kind") if isinstance(value, dict) else None


def claim_output_dir(path: str | os.PathLike, kind: str, what: str = "--out",
                     inputs: Iterable[str | os.PathLike | None] = ()) -> bool:
    """Check that folder ``path`` may be written by the command of ``kind``.

    Returns ``False`` when ``path`` does not exist or is empty (a fresh output), ``True`` when it
    holds an earlier output of the same kind (to resume or replace), as its marker
    (:func:`mark_output_dir`) proves. Anything else — a file, a folder without the marker of this
    kind, whatever files it holds — is an :class:`~kittiodom.errors.InputError`: kittiodom never
    replaces what is not its own. So is any of the command's ``inputs`` (paths; ``None`` skipped)
    lying inside ``path`` or being it: replacing the output would delete its own input.
    """
    from kittiodom.errors import InputError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{what}: exists and is not a folder", path)
    if not path.is_dir() or not any(path.iterdir()):
        return False
    found = output_kind(path)
    if found == kind:
        refuse_inputs_inside(path, inputs, what)  # ours, to be replaced or resumed: not over its own inputs
        return True
    if found is not None:
        raise InputError(f"{what}: holds the output of 'kittiodom {found}', not of {kind}; refusing to replace it", path)
    names = sorted(p.name for p in path.iterdir())
    shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    raise InputError(f"{what}: not a kittiodom {kind} output (the folder holds {shown}); refusing to replace it", path)


def refuse_inputs_inside(out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None], what: str = "--out") -> None:
    """:class:`~kittiodom.errors.InputError` naming the first of ``inputs`` (``None`` skipped) that
    is the output folder ``out`` or lies inside it (symbolic links resolved)."""
    from kittiodom.errors import InputError

    root = Path(out).expanduser().resolve()
    for item in inputs:
        if item is None or str(item) == "":
            continue
        if Path(item).expanduser().resolve().is_relative_to(root):
            raise InputError(f"an input lies inside the output folder ({what} {out}); replacing the output would "
                             "delete it: choose another --out or move the input", item)


def mark_output_dir(path: str | os.PathLike, kind: str) -> None:
    """Record that folder ``path`` is an output of the command of ``kind`` (see :func:`claim_output_dir`)."""
    from kittiodom import __version__

    write_json(Path(path) / OUTPUT_MARKER, {"kind": kind, "version": __version__})


LOCK_LINE = "kittiodom output lock\n"
"""The content of a lock file :func:`output_lock` made (what proves it kittiodom's, to remove)."""


def _open_lock(lock: Path) -> int:
    """A descriptor of lock file ``lock``, made (holding :data:`LOCK_LINE` from its first moment:
    written under a temporary name, then linked into place) unless a file of that name exists."""
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(lock.name), dir=lock.parent)
    try:
        os.write(fd, LOCK_LINE.encode())
        os.fchmod(fd, 0o666 & ~_umask())
        try:
            os.link(tmp, lock)  # fails if a file of that name exists: never replaced
        except FileExistsError:
            pass
        except OSError:  # a file system without hard links: create it in place
            with contextlib.suppress(FileExistsError):
                os.close(os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 & ~_umask()))
                lock.write_text(LOCK_LINE)
    finally:
        os.close(fd)
        Path(tmp).unlink(missing_ok=True)
    return os.open(lock, os.O_RDONLY | os.O_NOFOLLOW)


@contextlib.contextmanager
def output_lock(path: str | os.PathLike, what: str = "--out") -> Iterator[None]:
    """Hold the one writer's lock of output folder ``path`` while the block runs.

    The lock is an ``flock`` on ``.NAME.lock`` beside the folder (released by the system if the
    process dies). A second kittiodom run writing the same folder meanwhile is refused with an
    :class:`~kittiodom.errors.InputError` instead of interleaving its files with the first's. The
    lock file is removed when the block ends if it is kittiodom's (it holds :data:`LOCK_LINE`: made
    by this run or by one that was killed); a file of that name that is not is used as it is and
    left in place.
    """
    import fcntl

    from kittiodom.errors import InputError

    path = Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.parent / f".{path.name}.lock"
    while True:
        try:
            fd = _open_lock(lock)
        except OSError as exc:  # a read-only, immutable or full parent folder: name the output, not the lock file
            raise OSError(exc.errno, f"{what}: cannot write here: {exc.strerror}", str(path)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(f"{what}: another kittiodom run is writing this folder now; wait for it to finish "
                             "or choose another folder", path) from None
        try:
            if os.stat(lock, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:
                break  # the lock file is still the one on disk (not removed by a run that just ended)
        except FileNotFoundError:
            pass
        os.close(fd)
    remove_leftovers(lock.parent, f".{glob.escape(lock.name)}.tmp-*")  # of a run killed while making its lock file
    try:
        ours = os.pread(fd, len(LOCK_LINE) + 1, 0) == LOCK_LINE.encode()
    except OSError:
        ours = False
    try:
        yield
    finally:
        if ours:
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()  # removed while still held: a run waiting on the old file retries above
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


@contextlib.contextmanager
def discard_if_unused(path: str | os.PathLike, disposable: Callable[[Path], bool] | None = None) -> Iterator[None]:
    """Run the block; if it fails and output folder ``path`` did not exist before, remove the folder
    again when it holds nothing worth keeping: only its marker (:data:`OUTPUT_MARKER`), empty folders
    and files that ``disposable(file)`` accepts. Work done so far (e.g. finished frames, kept to
    resume) is never removed, nor is a folder that existed before."""
    path = Path(path)
    existed = path.exists()
    try:
        yield
    except BaseException:
        if not existed and path.is_dir():
            files = [p for p in path.rglob("*") if not p.is_dir()]
            if all(p == path / OUTPUT_MARKER or (disposable is not None and disposable(p)) for p in files):
                shutil.rmtree(path, ignore_errors=True)
        raise
