"""The scratch pool (pipeline/scratch.py): reuse only of memory nobody holds, same results."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from pipeline.edges import detect_edges
from pipeline.scratch import (DEFAULT_MAX_BYTES, DEFAULT_MIN_BYTES, clear_scratch, scratch_array,
                              scratch_stats, set_scratch_limits)

MB = 1 << 20


@pytest.fixture
def pool():
    """A clean pool with the default limits, restored after the test."""
    clear_scratch()
    set_scratch_limits(max_bytes=DEFAULT_MAX_BYTES, min_bytes=DEFAULT_MIN_BYTES)
    yield
    clear_scratch()
    set_scratch_limits(max_bytes=DEFAULT_MAX_BYTES, min_bytes=DEFAULT_MIN_BYTES)


def _addr(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def test_released_memory_is_reused_and_zeroed_on_request(pool):
    a = scratch_array("t.a", (1024, 2048), np.float32)
    a[:] = 7.0
    where = _addr(a)
    del a
    b = scratch_array("t.a", (1024, 2048), np.float32)
    assert _addr(b) == where  # the same pages
    del b
    c = scratch_array("t.a", (4096, 1100), np.uint8, zero=True)  # smaller, other dtype, zeroed
    assert _addr(c) == where and c.shape == (4096, 1100) and c.dtype == np.uint8
    assert not c.any()
    assert scratch_stats()["reused"] == 2


@pytest.mark.parametrize("hold", ["array", "view", "reshape", "ravel"])
def test_memory_still_referenced_is_never_handed_out(pool, hold):
    a = scratch_array("t.b", (1024, 1024), np.float64)
    a[:] = 1.0
    kept = {"array": a, "view": a[10:20], "reshape": a.reshape(-1, 2), "ravel": a.ravel()}[hold]
    del a
    b = scratch_array("t.b", (1024, 1024), np.float64)  # a second buffer of the key
    b[:] = 2.0  # must not write into what `kept` sees
    assert np.all(kept == 1.0)
    assert scratch_stats()["fresh"] == 2 and scratch_stats()["reused"] == 0
    del b, kept
    set_scratch_limits(max_bytes=9 * MB)  # room for one of the two 8 MiB buffers only
    c = scratch_array("t.b", (1024, 1024), np.float64)  # free again: reused
    assert scratch_stats()["reused"] == 1
    d = scratch_array("t.b", (1024, 1024), np.float64)  # c holds it: a plain array
    assert scratch_stats()["busy"] == 1 and _addr(d) != _addr(c)
    del c, d


def test_small_arrays_and_a_zero_cap_bypass_the_pool(pool):
    small = scratch_array("t.c", 100, np.int64, zero=True)
    assert small.shape == (100,) and not small.any()
    set_scratch_limits(max_bytes=0)
    a = scratch_array("t.d", (2048, 2048), np.float32, zero=True)
    assert not a.any()
    st = scratch_stats()
    assert st["unpooled"] == 2 and st["pooled_bytes"] == 0


def test_a_small_image_is_served_from_the_pool(pool):
    # A 640 x 480 image's temporaries are 0.3-2.5 MB: below the old 4 MiB floor each was
    # fresh memory from the kernel on every call (glibc maps and unmaps arrays that size).
    img = np.random.default_rng(3).uniform(0, 255, (480, 640)).astype(np.float32)
    first = detect_edges(img)
    del first
    before = scratch_stats()
    again = detect_edges(img)
    after = scratch_stats()
    assert after["fresh"] == before["fresh"] and after["unpooled"] == before["unpooled"]
    assert after["reused"] > before["reused"]
    assert again.gx.shape == (480, 640)


def test_growing_keys_respect_the_cap(pool):
    set_scratch_limits(max_bytes=40 * MB)
    a = scratch_array("t.e", 16 * MB, np.uint8)
    b = scratch_array("t.f", 16 * MB, np.uint8)
    c = scratch_array("t.g", 16 * MB, np.uint8)  # would exceed 40 MiB: a plain array
    assert scratch_stats()["unpooled"] == 1 and scratch_stats()["pooled_bytes"] <= 40 * MB
    del a, b, c
    with pytest.raises(ValueError):
        set_scratch_limits(max_bytes=-1)


def test_concurrent_requests_never_share_a_buffer(pool):
    got, barrier = [], threading.Barrier(4)

    def work(i):
        barrier.wait()
        a = scratch_array("t.h", (1024, 1024), np.float32)
        a[:] = i
        barrier.wait()  # all four hold theirs now
        got.append((i, bool(np.all(a == i)), _addr(a)))
        barrier.wait()

    ts = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert all(ok for _, ok, _ in got)
    assert len({addr for _, _, addr in got}) == 4
    # The key now holds four buffers: four requests at once again reuse them all, none of
    # them faults in fresh memory.
    before = scratch_stats()
    got, ts = [], [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    after = scratch_stats()
    assert after["reused"] - before["reused"] == 4 and after["fresh"] == before["fresh"]
    assert all(ok for _, ok, _ in got) and len({addr for _, _, addr in got}) == 4


def test_edges_of_a_new_tile_leave_a_held_result_intact(pool):
    rng = np.random.default_rng(5)
    img1 = rng.normal(128, 30, (1200, 1100)).astype(np.float32)
    img2 = rng.normal(128, 30, (1200, 1100)).astype(np.float32)
    e1 = detect_edges(img1)
    snap = (e1.gx.copy(), e1.mask.copy(), e1.labels.copy(), e1.indices.copy())
    e2 = detect_edges(img2)  # e1 still held: fresh memory
    assert all(np.array_equal(a, b) for a, b in zip(snap, (e1.gx, e1.mask, e1.labels,
                                                           e1.indices)))
    del e1
    e3 = detect_edges(img1)  # e1's buffers are free now: reused, and the same edges
    assert np.array_equal(e3.gx, snap[0]) and np.array_equal(e3.mask, snap[1])
    assert np.array_equal(e3.labels, snap[2]) and np.array_equal(e3.indices, snap[3])
    set_scratch_limits(max_bytes=0)  # and without the pool
    e4 = detect_edges(img2)
    assert np.array_equal(e4.mask, e2.mask) and np.array_equal(e4.gx, e2.gx)


def test_edges_do_not_depend_on_what_a_reused_buffer_held(pool):
    # The NMS writes every pixel of state and labels off the 1-px border and only the border
    # is zeroed: a pooled buffer full of garbage gives the same edges as fresh zeros.
    img = np.random.default_rng(6).normal(128, 30, (2100, 2050)).astype(np.float32)  # > 4 MB
    set_scratch_limits(max_bytes=0)
    ref = detect_edges(img)
    set_scratch_limits(max_bytes=768 * MB)
    for key in ("edges.state", "edges.labels"):
        junk = scratch_array(key, (2100, 2050), np.uint8)
        junk.fill(255)
        del junk
    got = detect_edges(img)
    assert scratch_stats()["reused"] >= 2
    assert np.array_equal(got.mask, ref.mask) and np.array_equal(got.labels, ref.labels)
    assert np.array_equal(got.indices, ref.indices)
