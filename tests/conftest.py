"""Shared fixtures: a live uvicorn server (real sockets, real ASGI server), synthetic images."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
ARTIFACTS = ROOT / "artifacts"


def shared_path(*parts: str) -> Path:
    """A path under ../shared, or skip the test when it is absent (a clone elsewhere)."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is not available on this machine")
    return p


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    def __init__(self, env: dict[str, str] | None = None, workers: int = 1):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        ARTIFACTS.mkdir(exist_ok=True)
        self.log = open(ARTIFACTS / f"uvicorn-{self.port}.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "service.app:app", "--host", "127.0.0.1",
             "--port", str(self.port), "--workers", str(workers)],
            cwd=ROOT, env=full_env, stdout=self.log, stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"uvicorn exited: see {self.log.name}")
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.2)
        self.stop()
        raise RuntimeError("uvicorn did not become healthy in 60 s")

    def client(self, timeout: float = 120) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=timeout)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


@pytest.fixture(scope="session")
def server():
    """One live uvicorn with the default settings, shared by the HTTP tests."""
    s = LiveServer()
    yield s
    s.stop()


@pytest.fixture(scope="session")
def small_server():
    """A live uvicorn with tiny limits, for the over-size tests."""
    s = LiveServer(env={"SIDEVIEW_MAX_UPLOAD_BYTES": "200000", "SIDEVIEW_MAX_PIXELS": "250000",
                        "SIDEVIEW_MAX_FACES": "2000"})
    yield s
    s.stop()


@pytest.fixture(scope="session")
def client(server):
    with server.client() as c:
        yield c


def png_bytes(img: np.ndarray) -> bytes:
    """Encode an RGB (or grey) uint8/uint16 array as PNG."""
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[:, :, ::-1]
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def rectangles_image(size=(256, 256), rects=(((60, 50), (180, 140)),), fg=200, bg=40,
                     angle_deg=0.0, noise=2.0, seed=0, dtype=np.uint8) -> np.ndarray:
    """Grey image of filled (optionally rotated) rectangles, blurred, with Gaussian noise."""
    h, w = size
    img = np.full((h, w), bg, np.float32)
    for (x0, y0), (x1, y1) in rects:
        c = ((x0 + x1) / 2, (y0 + y1) / 2)
        box = cv2.boxPoints((c, (x1 - x0, y1 - y0), angle_deg))
        cv2.fillPoly(img, [np.round(box * 16).astype(np.int32)], float(fg), lineType=cv2.LINE_AA, shift=4)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    img += np.random.default_rng(seed).normal(0, noise, img.shape).astype(np.float32)
    if dtype == np.uint16:
        return np.clip(img * 4 + 1000, 0, 65535).astype(np.uint16)
    return np.clip(img, 0, 255).astype(np.uint8)
