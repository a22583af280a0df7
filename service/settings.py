"""Service settings, read from the environment (prefix ``SIDEVIEW_``), with embedded defaults so
``make serve`` needs nothing else."""
from __future__ import annotations

import os
from functools import lru_cache

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Every knob of the service. ``SIDEVIEW_MAX_UPLOAD_BYTES=1000000`` sets ``max_upload_bytes``."""

    model_config = SettingsConfigDict(env_prefix="SIDEVIEW_", extra="ignore")

    max_upload_bytes: int = Field(256 * 1024 * 1024, gt=0, description="Largest request body (bytes)")
    max_pixels: int = Field(100_000_000, gt=0, description="Largest tile (pixels), checked before decoding")
    max_faces: int = Field(200_000, gt=0, description="Largest city model (triangles after loading)")
    cpu_threads: int = Field(
        default_factory=lambda: max(1, os.cpu_count() or 1),
        gt=0,
        description="Requests computed at once (each on one worker thread)",
    )
    request_timeout_s: float = Field(300.0, gt=0, description="Time budget of one synchronous request")
    redis_url: str | None = Field(None, description="Redis for the job queue; in-process executor when unset")
    job_ttl_s: int = Field(24 * 3600, gt=0, description="How long job inputs and results are kept")
    # --- jobs (service/jobs.py, service/worker.py) ---
    job_timeout_s: int = Field(3600, gt=0, description="Longest run of one job before its worker stops it")
    job_retries: int = Field(
        2, ge=0, le=10, description="Times a job is re-run after its worker died mid-job (then it fails with a reason)"
    )
    job_queue_limit: int = Field(
        100, gt=0, description="Jobs waiting to start at most; beyond it POST /jobs/... answers 503"
    )
    job_threads: int = Field(
        default_factory=lambda: max(1, (os.cpu_count() or 1) // 2),
        gt=0,
        description="In-process executor (no redis_url): jobs computed at once, each on one thread",
    )
    worker_heartbeat_s: int = Field(
        10, gt=0, description="Redis worker: how often a busy worker proves it is alive"
    )
    worker_grace_s: int = Field(
        60, gt=0, description="Redis worker: heartbeat silence after which its job counts as abandoned and is retried"
    )
    worker_maintenance_s: int = Field(
        60, gt=0, description="Redis worker: how often a worker looks for abandoned jobs of dead workers"
    )
    scratch_max_mib: int = Field(
        768, ge=0,
        description="Memory kept between requests for the large per-tile arrays (pipeline/scratch.py; "
                    "0 = none, every request allocates afresh)",
    )
    job_huge_pages: bool = Field(
        False,
        description="Redis worker: let numpy back a job's large arrays with transparent huge pages. Off: "
                    "each job runs in a fresh fork, and on VMs that hand free memory back to the host "
                    "(virtio-balloon free page reporting) every fresh 2 MB page is a host fault",
    )
    log_level: str = Field("INFO", description="Logging level")
    warmup: bool = Field(True, description="Load the compiled kernels at start-up on a background thread")


@lru_cache
def get_settings() -> Settings:
    return Settings()
