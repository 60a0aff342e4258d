"""Atomic file writes: a crash or interrupt never leaves a half-written file behind."""
from __future__ import annotations

import contextlib
import math
import os
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Write to a temporary file beside ``path`` and rename it into place on success."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    with atomic_write(path, "wb") as fh:
        fh.write(data)


def atomic_write_text(path, text: str) -> None:
    with atomic_write(path, "w") as fh:
        fh.write(text)


def check_output_dir(path, option: str = "--out", input_dirs=()) -> Path:
    """Make sure ``path`` is (or can become) a writable folder, before any work is done:
    created if missing, probed with a temporary file. Raises ``InputError`` naming ``option``
    (an empty path, a file in the way, no permission, a read-only disk, or one of ``input_dirs``:
    the folders the command reads, whose files its own would replace or join)."""
    from .errors import InputError

    if not os.fspath(path):
        raise InputError(f"{option}: an empty path (give a folder; '.' for this one)")
    p = Path(path)
    for q in input_dirs:
        if q is not None and _same_file(p, Path(q)):
            raise InputError(f"{option} {p}: is the folder of an input ({q}); its files would be "
                             "overwritten or read back as inputs: choose another folder")
    if p.exists() and not p.is_dir():
        raise InputError(f"{option} {p}: exists and is not a folder, cannot write there")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".markerdepth-probe-", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(f"{option} {p}: cannot write there ({e.strerror or e})") from None
    return p


def check_output_file(path, option: str = "--out", inputs=()) -> Path:
    """Make sure the file ``path`` can be written (its folder made and probed, the path not a
    folder, an existing file writable), before any work is done; ``InputError`` otherwise. Also
    refused: an empty path, a path ending in a separator (a folder meant, a file would be
    written), an existing path that is no regular file (a device, a pipe: results go to a
    temporary file moved into place, which would replace it), and one of ``inputs`` (the files
    the command reads: writing the results over them would destroy them)."""
    from .errors import InputError

    text = os.fspath(path)
    if not text:
        raise InputError(f"{option}: an empty path")
    if text.endswith(("/", os.sep)):
        raise InputError(f"{option} {text}: ends in a path separator; give a file name")
    p = Path(text)
    if p.is_dir():
        raise InputError(f"{option} {p}: is a folder, not a file")
    if p.exists() and not p.is_file():
        raise InputError(f"{option} {p}: exists and is not a regular file (a device or a pipe); "
                         "results are written to a new file and moved into place")
    for q in inputs:
        if q is not None and _same_file(p, Path(q)):
            raise InputError(f"{option} {p}: is one of the inputs ({q}); writing there would destroy it")
    check_output_dir(p.parent if str(p.parent) else Path("."), option)
    if p.exists():
        try:
            with open(p, "ab"):
                pass
        except OSError as e:
            raise InputError(f"{option} {p}: cannot write it ({e.strerror or e})") from None
    return p


def _same_file(a: Path, b: Path) -> bool:
    """True when ``a`` and ``b`` name one file (existing: the same inode; else the same resolved path)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
        return a.resolve() == b.resolve()
    except OSError:
        return False


@contextlib.contextmanager
def results_writer(path):
    """Write a results file the one way every command does: lines go to ``PATH.partial``
    (created exclusively: a second run writing the same ``PATH`` is refused while the first
    runs), which is moved onto ``PATH`` when the block ends normally. An interrupt or a crash
    leaves ``PATH.partial`` with every line written so far, and ``PATH`` as it was. ``None``:
    standard output."""
    import sys

    from .errors import InputError

    if path is None:
        yield sys.stdout
        return
    p = Path(path)
    part = p.with_name(p.name + ".partial")
    try:
        fh = open(part, "x", encoding="utf-8")
    except FileExistsError:
        raise InputError(f"{p}: {part.name} exists: another run is writing it, or one was interrupted "
                         "(keep what it holds, or remove it)") from None
    except OSError as e:
        raise InputError(f"{p}: cannot write ({e.strerror or e})") from None
    ok = False
    try:
        yield fh
        ok = True
    finally:
        fh.close()
        if ok:
            os.replace(part, p)


def json_safe(obj):
    """NaN and infinities to None (JSON has no NaN), recursively; NumPy scalars to Python; a
    result object (``to_dict()``, e.g. ``RangeResult``) as its dict."""
    if hasattr(obj, "to_dict") and callable(obj.to_dict):
        obj = obj.to_dict()
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
