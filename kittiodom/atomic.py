"""Atomic writes: write to a temporary name beside the target, then rename.

A reader never sees a half-written file, and an interrupted job leaves only ``*.tmp-*``
names that the next run ignores or overwrites.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path; on success it is renamed onto ``target``, on error removed."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.tmp-", dir=target.parent)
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
    temporary directory is removed and ``target`` is left as it was. With ``remove_stale`` (for a
    caller that holds :func:`output_lock` of ``target``, so that no other run is building one) the
    temporary folders of a run that was killed (``.NAME.tmp-*``, ``.NAME.old-*``) are removed first.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    if remove_stale:
        for pattern in (f".{target.name}.tmp-*", f".{target.name}.old-*"):
            for stale in target.parent.glob(pattern):
                if stale.is_dir() and not stale.is_symlink():
                    shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    try:
        yield tmp
        if target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}")
            os.replace(target, old)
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


@contextlib.contextmanager
def output_lock(path: str | os.PathLike, what: str = "--out") -> Iterator[None]:
    """Hold the one writer's lock of output folder ``path`` while the block runs.

    The lock is an ``flock`` on ``.NAME.lock`` beside the folder, removed and released when the
    block ends (released by the system if the process dies). A second kittiodom run writing the
    same folder meanwhile is refused with an :class:`~kittiodom.errors.InputError` instead of
    interleaving its files with the first's.
    """
    import fcntl

    from kittiodom.errors import InputError

    path = Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.parent / f".{path.name}.lock"
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
        except OSError as exc:  # a read-only, immutable or full parent folder: name the output, not the lock file
            raise OSError(exc.errno, f"{what}: cannot write here: {exc.strerror}", str(path)) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(f"{what}: another kittiodom run is writing this folder now; wait for it to finish "
                             "or choose another folder", path) from None
        try:
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                break  # the lock file is still the one on disk (not removed by a run that just ended)
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        yield
    finally:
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
