"""Schemathesis against the live app's OpenAPI: no 5xx, every response conforms to the schema.

All checks are on except ``positive_data_acceptance``: the schema can say that ``image`` is a
binary string, but no schema can say "a decodable PNG", so a schema-valid random byte string is
rightly refused with a 4xx problem. Bounded: a fixed number of examples per operation.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ARTIFACTS

MAX_EXAMPLES = int(os.environ.get("SIDEVIEW_FUZZ_EXAMPLES", "25"))


def test_schemathesis_all_checks(server):
    exe = Path(sys.executable).with_name("schemathesis")
    if not exe.exists():
        exe = shutil.which("schemathesis")
    if not exe:
        pytest.skip("schemathesis is not installed (pip install -e '.[test]')")
    ARTIFACTS.mkdir(exist_ok=True)
    cmd = [str(exe), "run", f"{server.url}/openapi.json", "--checks", "all",
           "--exclude-checks", "positive_data_acceptance", "--max-examples", str(MAX_EXAMPLES),
           "--workers", "1", "--seed", "20261213", "--request-timeout", "60",
           "--exclude-path", "/jobs/{job_id}", "--exclude-path", "/jobs/{job_id}/result",
           "--report", "junit", "--report-dir", str(ARTIFACTS / "schemathesis")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    (ARTIFACTS / "schemathesis.log").write_text(proc.stdout + proc.stderr)
    assert proc.returncode == 0, proc.stdout[-6000:]
    assert server.alive()
