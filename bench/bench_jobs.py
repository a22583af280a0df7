"""A queued job's run in a fresh work horse, with and without transparent huge pages.

Command (from the repository root)::

    .venv/bin/python -m bench.bench_jobs                 # 3 rounds on the dense 4096^2 tile
    .venv/bin/python -m bench.bench_jobs --rounds 5 --pause 3

RQ runs every job in a freshly forked "work horse" (service/worker.py), so all of a job's large
arrays are fresh memory. This bench does what the worker does -- load the kernels once in a
parent (``service.worker.warm_up``), then fork a horse per job -- and runs a /features job on
the dense simulated tile of ``bench/bench_features.py`` in each horse, alternating numpy's huge
pages on (numpy's default) and off (``SIDEVIEW_JOB_HUGE_PAGES``'s default), with a pause
between jobs as a worker has between requests (free memory is handed back to a VM's host after
about two seconds). It prints wall, user and system time per job. On a VM without free page
reporting both columns should be close; with it, the fresh huge pages cost ~0.3 ms each.
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")


def _job_in_horse(data: bytes, huge: bool) -> tuple[float, float, float]:
    from service import work
    from service.worker import set_huge_pages

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the horse
        os.close(r)
        code = 1
        try:
            set_huge_pages(huge)
            u0 = resource.getrusage(resource.RUSAGE_SELF)
            t0 = time.perf_counter()
            work.run("features", data, None, None, {})
            t1 = time.perf_counter()
            u1 = resource.getrusage(resource.RUSAGE_SELF)
            os.write(w, f"{t1 - t0} {u1.ru_utime - u0.ru_utime} {u1.ru_stime - u0.ru_stime}".encode())
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    _, status = os.waitpid(pid, 0)
    out = os.read(r, 200).decode()
    os.close(r)
    if status != 0 or not out:
        raise RuntimeError("the horse failed")
    wall, usr, sys_ = (float(x) for x in out.split())
    return wall, usr, sys_


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3, help="jobs per setting (alternating)")
    ap.add_argument("--pause", type=float, default=3.0, help="seconds between jobs")
    args = ap.parse_args()

    from bench.bench_features import tiles
    from service.worker import warm_up

    data = tiles(True)["simulated 4096^2 (200 bldg)"]
    warm_up()
    rows: dict[bool, list[tuple[float, float, float]]] = {True: [], False: []}
    for _ in range(args.rounds):
        for huge in (True, False):
            time.sleep(args.pause)
            rows[huge].append(_job_in_horse(data, huge))
    print(f"/features job on the dense 4096^2 tile in a fresh work horse, {args.rounds} rounds "
          f"(median; min-max wall)")
    print(f"{'numpy huge pages':<34}{'wall ms':>9}{'user ms':>9}{'sys ms':>9}   wall range")
    for huge, label in ((True, "on (numpy's default)"), (False, "off (SIDEVIEW_JOB_HUGE_PAGES=false)")):
        r = rows[huge]
        med = [statistics.median(x[i] for x in r) * 1e3 for i in range(3)]
        lo, hi = min(x[0] for x in r) * 1e3, max(x[0] for x in r) * 1e3
        print(f"{label:<34}{med[0]:9.0f}{med[1]:9.0f}{med[2]:9.0f}   {lo:.0f}-{hi:.0f}")


if __name__ == "__main__":
    main()
