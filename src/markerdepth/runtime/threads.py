"""Bound the thread pools the runtime touches: OpenCV's, and the BLAS library NumPy uses.

ONNX Runtime's pools are set per session (``model_file.load_session_and_metadata``). NumPy has
no call for its BLAS pool: a multithreaded OpenBLAS (NumPy 1.x wheels, many system builds)
runs the refiner's small solves and products on every core, with more time spent waking
threads than computing (measured in issue 13: 112-167 ms a frame instead of 14-21 ms). The
environment variable ``OPENBLAS_NUM_THREADS`` works only before NumPy is imported; here the
library NumPy loaded is found and told directly, the way ``threadpoolctl`` does, without it:
OpenBLAS (``openblas_set_num_threads``, also the 64-bit-integer and ``scipy_openblas``
builds NumPy 2 ships) and MKL (``MKL_Set_Num_Threads``). Process-wide, like OpenCV's.
"""
from __future__ import annotations

import ctypes
import numbers
import os
from pathlib import Path

_OPENBLAS = ("openblas_set_num_threads", "openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
             "scipy_openblas_set_num_threads64_")
_OPENBLAS_GET = ("openblas_get_num_threads", "openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
                 "scipy_openblas_get_num_threads64_")


def _blas_libraries() -> list[Path]:
    """Paths of the OpenBLAS / MKL libraries this process has loaded (Linux: from
    ``/proc/self/maps``), else those shipped beside NumPy (its wheels' ``numpy.libs`` or
    ``.dylibs``)."""
    import numpy

    found: list[Path] = []
    maps = Path("/proc/self/maps")
    if maps.is_file():
        try:
            for line in maps.read_text().splitlines():
                parts = line.split(maxsplit=5)
                if len(parts) == 6 and ("openblas" in parts[5].lower() or "mkl_rt" in parts[5].lower()):
                    p = Path(parts[5].strip())
                    if p not in found:
                        found.append(p)
        except OSError:
            pass
    if not found:
        root = Path(numpy.__file__).resolve().parent
        for d in (root.parent / "numpy.libs", root / ".dylibs", root / ".libs"):
            if d.is_dir():
                found += sorted(p for p in d.iterdir() if "openblas" in p.name.lower())
    return found


def _blas_calls(path: Path):
    """``(set(n), get() or None)`` of the BLAS library at ``path`` (already loaded), or None."""
    try:
        lib = ctypes.CDLL(str(path), mode=getattr(os, "RTLD_NOLOAD", 0) | ctypes.RTLD_GLOBAL)
    except OSError:
        return None
    if "mkl" in path.name.lower():
        fn, get = getattr(lib, "MKL_Set_Num_Threads", None), getattr(lib, "MKL_Get_Max_Threads", None)
        return None if fn is None else (lambda n: fn(ctypes.c_int(n)), get)
    for name, get_name in zip(_OPENBLAS, _OPENBLAS_GET):
        fn = getattr(lib, name, None)
        if fn is not None:
            return (lambda n: fn(ctypes.c_int(n))), getattr(lib, get_name, None)
    return None


def blas_thread_counts() -> dict[str, int | None]:
    """``{library file name: its thread count now}`` (read from the library; None where it has
    no getter) for every OpenBLAS / MKL library NumPy may use."""
    out = {}
    for path in _blas_libraries():
        calls = _blas_calls(path)
        if calls is not None:
            out[path.name] = int(calls[1]()) if calls[1] is not None else None
    return out


def limit_blas_threads(n: int) -> dict[str, int]:
    """Set the thread count of every OpenBLAS / MKL library NumPy may use to ``n``. Returns
    ``{library file name: threads now}`` for those found and set (empty when NumPy's BLAS
    is single-threaded or unknown, e.g. Apple's Accelerate)."""
    n = max(1, int(n))
    done: dict[str, int] = {}
    for path in _blas_libraries():
        calls = _blas_calls(path)
        if calls is None:
            continue
        calls[0](n)
        done[path.name] = int(calls[1]()) if calls[1] is not None else n
    return done


MAX_THREADS = 256  # more threads than any small CPU has cores: each costs a stack, and 100000 took 2.5 GB


def check_threads(n, name: str = "threads (--threads)") -> int:
    """``n`` as a thread count: an integer 1 to :data:`MAX_THREADS`, else ``InputError`` naming
    ``name`` (0 or -4 were taken as 1 before, silently)."""
    from ..errors import InputError

    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or not 1 <= n <= MAX_THREADS:
        raise InputError(f"{name}: {n!r} is not a whole number of threads from 1 to {MAX_THREADS}")
    return n


def limit_threads(n: int) -> dict[str, int]:
    """Bound OpenCV's pool and NumPy's BLAS to ``n`` threads (see the module docstring)."""
    import cv2

    n = int(check_threads(n))
    cv2.setNumThreads(n)
    return {"opencv": n, **limit_blas_threads(n)}
