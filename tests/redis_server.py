"""A real ``redis-server`` for the tests: a free port, a temp dir, AOF on, start/stop/restart.

CI installs the binary with ``apt-get install -y redis-server``; where it is absent the tests
that need it skip with that hint.
"""
from __future__ import annotations

import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from .conftest import ARTIFACTS, free_port

BINARY = "redis-server"


def require_redis_server() -> str:
    path = shutil.which(BINARY)
    if path is None:
        pytest.skip("redis-server is not installed (CI: apt-get install -y redis-server)")
    return path


class RedisServer:
    """One ``redis-server`` with append-only persistence in its own directory.

    ``appendfsync always`` so that a restart keeps every write the tests made; the data directory
    survives ``stop``/``start`` so that a restart reloads the AOF.
    """

    def __init__(self, port: int | None = None, data_dir: Path | None = None):
        self.binary = require_redis_server()
        self.port = port or free_port()
        self._tmp = None
        if data_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="sideview-redis-")
            data_dir = Path(self._tmp.name)
        self.dir = Path(data_dir)
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None
        self.log = None

    def start(self, timeout_s: float = 10.0) -> "RedisServer":
        ARTIFACTS.mkdir(exist_ok=True)
        self.log = open(ARTIFACTS / f"redis-{self.port}.log", "a")
        self.proc = subprocess.Popen(
            [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.dir),
             "--appendonly", "yes", "--appendfsync", "always", "--save", "",
             "--daemonize", "no", "--protected-mode", "yes", "--loglevel", "notice"],
            stdout=self.log, stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"redis-server exited with {self.proc.returncode}: see {self.log.name}")
            if self.ping():
                return self
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"redis-server did not answer within {timeout_s} s")

    def ping(self) -> bool:
        import redis

        try:
            return bool(redis.Redis(port=self.port, socket_timeout=0.5, socket_connect_timeout=0.5).ping())
        except redis.exceptions.RedisError:
            return False

    def client(self):
        import redis

        return redis.Redis.from_url(self.url)

    def stop(self) -> None:
        """SIGTERM: Redis fsyncs its AOF and exits (a clean shutdown)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None
        if self.log is not None:
            self.log.close()
            self.log = None

    def restart(self) -> None:
        self.stop()
        self.start()

    def close(self) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()

    def __enter__(self) -> "RedisServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
