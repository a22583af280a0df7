"""Reused memory for the large per-tile arrays of the pipeline.

A 4096 x 4096 tile needs ~300 MB of full-size arrays per request (the intensity, both
gradients, the edge state and labels, the survivor and tracking buffers). Allocated afresh,
each is new memory from the kernel: every page is faulted in and zeroed on first touch, which
on the dense simulated tile cost 50-120 ms of system time per /features call on this project's
(virtualised) test machine, more than some whole stages. Here such arrays come from a small
pool of raw buffers kept between calls, so a warm process writes into pages it already owns.

Safety does not depend on callers giving buffers back: a buffer is handed out only while no
array but the pool references it. Every array that shares its memory (a view, a reshape, an
``EdgeMap`` holding one) keeps a reference to the buffer object, so while any result of an
earlier call is alive its buffer is busy. The check and the hand-out happen under one lock, so
concurrent requests never share a buffer. A key holds as many buffers as were busy at once
(within the cap): two requests computed at the same time each find their own on the next
pair, instead of the second one faulting in fresh memory every time (on a VM that hands
free memory back to its host, ~1 s of page faults per 4096^2 request).

Arrays below ``min_bytes`` (default 64 KiB) are ordinary allocations: the allocator's free
lists serve those well. Above that, glibc maps an array afresh and returns it to the kernel when
it is freed (its mmap and trim thresholds), so a medium one is new memory on every call too: a
640 x 480 image's ~4 MB of such temporaries cost ~1,100 page faults and 1.3-2.5 ms of system
time per ``detect_lines`` call, of ~7-10 ms (pooled from 64 KiB instead of 4 MiB: 5.5-6.3 ms,
no faults; YorkUrban's 34 images, alternating processes). The pool never holds more than
``max_bytes`` in all (default 768 MiB: one
dense 4096^2 request takes ~430 MB, so a second concurrent one is pooled only in part; raise
it to ~450 MiB per request computed at once to pool them all; set 0 to turn the pool off,
e.g. for memory-tight deployments: results are the same either way).
"""
from __future__ import annotations

import math
import sys
import threading

import numpy as np

__all__ = ["scratch_array", "set_scratch_limits", "scratch_stats", "clear_scratch",
           "DEFAULT_MAX_BYTES", "DEFAULT_MIN_BYTES"]

_LOCK = threading.Lock()
_POOL: dict[str, list[np.ndarray]] = {}  # key -> flat uint8 buffers
#: Defaults of :func:`set_scratch_limits` (bytes; see the module notes).
DEFAULT_MAX_BYTES = 768 << 20
DEFAULT_MIN_BYTES = 64 << 10
_LIMITS = {"max_bytes": DEFAULT_MAX_BYTES, "min_bytes": DEFAULT_MIN_BYTES}
_STATS = {"reused": 0, "fresh": 0, "busy": 0, "unpooled": 0}


def _refs_when_free() -> int:
    """sys.getrefcount of a pooled buffer that nobody else holds, as scratch_array reads it
    (the list's reference, the loop's name, the call's argument: 3 on CPython 3.11; measured
    rather than assumed, as interpreters differ in what the call itself holds)."""
    bufs = [np.empty(1, np.uint8)]
    for buf in bufs:
        return sys.getrefcount(buf)
    raise AssertionError  # pragma: no cover


_FREE_REFCOUNT = _refs_when_free()


def set_scratch_limits(max_bytes: int | None = None, min_bytes: int | None = None) -> None:
    """Set the pool's total size cap and the smallest array it serves (bytes).

    Lowering ``max_bytes`` drops pooled buffers until the rest fit (arrays still in use keep
    their memory until released).
    """
    with _LOCK:
        if max_bytes is not None:
            if max_bytes < 0:
                raise ValueError("max_bytes must be >= 0")
            _LIMITS["max_bytes"] = int(max_bytes)
        if min_bytes is not None:
            if min_bytes < 0:
                raise ValueError("min_bytes must be >= 0")
            _LIMITS["min_bytes"] = int(min_bytes)
        while _pooled_bytes() > _LIMITS["max_bytes"]:
            key = max(_POOL, key=lambda k: max(b.nbytes for b in _POOL[k]))
            bufs = _POOL[key]
            bufs.remove(max(bufs, key=lambda b: b.nbytes))
            if not bufs:
                del _POOL[key]


def _pooled_bytes() -> int:
    return sum(b.nbytes for bufs in _POOL.values() for b in bufs)


def clear_scratch() -> None:
    """Forget every pooled buffer (their memory is freed once no array uses it) and reset
    the counters of :func:`scratch_stats`."""
    with _LOCK:
        _POOL.clear()
        for k in _STATS:
            _STATS[k] = 0


def scratch_stats() -> dict[str, int]:
    """Hand-outs so far: ``reused`` pooled memory, ``fresh`` (a new or grown pooled buffer),
    ``busy`` (the key's buffers were all in use and the cap left no room for another: a plain
    allocation), ``unpooled`` (too small, or over the cap); and ``pooled_bytes``."""
    with _LOCK:
        return dict(_STATS, pooled_bytes=_pooled_bytes())


def scratch_array(key: str, shape, dtype, *, zero: bool = False) -> np.ndarray:
    """A C-contiguous array of ``shape`` and ``dtype`` for the pipeline's temporary ``key``.

    Parameters
    ----------
    key : str
        Which temporary (one buffer per key: two arrays needed at once need two keys).
    shape : tuple of int
    dtype : numpy dtype
    zero : bool
        Fill with zeros (as ``np.zeros``); else the contents are arbitrary (``np.empty``).

    Returns
    -------
    ndarray
        Memory no other live array uses; it stays the caller's for as long as it (or any
        view of it) is referenced.
    """
    shape = (int(shape),) if isinstance(shape, (int, np.integer)) else tuple(int(s) for s in shape)
    dtype = np.dtype(dtype)
    if any(s < 0 for s in shape):
        raise ValueError(f"negative dimension in {shape}")
    nbytes = math.prod(shape) * dtype.itemsize
    with _LOCK:
        buf = None
        if nbytes < _LIMITS["min_bytes"]:
            _STATS["unpooled"] += 1
        else:
            bufs = _POOL.setdefault(key, [])
            fit = small = -1  # a free buffer that is large enough; a free one that is not
            i = 0
            for b in bufs:  # (the loop's name is the reference _FREE_REFCOUNT counts)
                if sys.getrefcount(b) <= _FREE_REFCOUNT:
                    if b.nbytes >= nbytes:
                        fit = i
                        break
                    small = i
                i += 1
            if fit >= 0:
                buf = bufs[fit]
                _STATS["reused"] += 1
            else:
                # a new buffer, in place of a free one too small, or beside the busy ones
                grown = bufs[small].nbytes if small >= 0 else 0
                size = nbytes + (nbytes >> 4)  # headroom: slightly larger tiles do not regrow it
                if _pooled_bytes() - grown + size <= _LIMITS["max_bytes"]:
                    buf = np.empty(size, np.uint8)
                    if small >= 0:
                        bufs[small] = buf
                    else:
                        bufs.append(buf)
                    _STATS["fresh"] += 1
                else:
                    if small >= 0:  # too small and no room to grow it: dropped
                        del bufs[small]
                    _STATS["busy" if bufs else "unpooled"] += 1
            if not bufs:
                del _POOL[key]
        if buf is not None:
            out = buf[:nbytes].view(dtype).reshape(shape)
    if buf is None:
        return np.zeros(shape, dtype) if zero else np.empty(shape, dtype)
    if zero:
        out.fill(0)
    return out
