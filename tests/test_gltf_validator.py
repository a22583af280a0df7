"""The Khronos glTF-Validator (npm "gltf-validator", tools/gltf-validator) on glbs the tests make.

Skips only when Node.js is not installed. The Makefile installs the validator with
``npm ci --prefix tools/gltf-validator``; when that was not run, this test runs it once itself.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from pipeline.gltf import export_glb
from pipeline.texture import TextureParams, map_textures
from tests.test_texture import CAM, SHAPE, ray_cast, scene

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "gltf-validator"


@pytest.fixture(scope="module")
def validator():
    node = shutil.which("node")
    if node is None:
        pytest.skip("Node.js is not installed: the Khronos glTF-Validator cannot run")
    if not (TOOL / "node_modules" / "gltf-validator").exists():
        npm = shutil.which("npm")
        if npm is None:
            pytest.fail("tools/gltf-validator is not installed and npm is missing: "
                        "run `npm ci --prefix tools/gltf-validator`")
        r = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--prefix", str(TOOL)],
                           capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            pytest.fail(f"`npm ci --prefix tools/gltf-validator` failed:\n{r.stderr[-2000:]}")

    def run(paths):
        r = subprocess.run([node, str(TOOL / "validate.mjs"), "--json", *map(str, paths)],
                           capture_output=True, text=True, timeout=300)
        assert r.stdout, r.stderr
        return r.returncode, json.loads(r.stdout)

    return run


def _glbs(tmp_path: Path) -> list[Path]:
    model, rc, img = scene(occluder=True)
    variants = {
        "png": TextureParams(),
        "jpeg": TextureParams(texture_image_format="jpeg", texture_unlit=False),
        "multi_atlas": TextureParams(texture_atlas_size=64, texture_max_side_px=56,
                                     texture_gutter_px=3, texture_oversample=2.0),
    }
    out = []
    for name, p in variants.items():
        path = tmp_path / f"{name}.glb"
        path.write_bytes(export_glb(map_textures(img, model, CAM, p, zbuffer=rc)))
        out.append(path)
    # Nothing seen: untextured only, no images.
    cam = CAM.with_offset(10_000.0, 10_000.0)
    tm = map_textures(img, model, cam, zbuffer=ray_cast(model, cam, SHAPE))
    path = tmp_path / "unseen.glb"
    path.write_bytes(export_glb(tm))
    out.append(path)
    # 16-bit, 4-band input.
    img16 = np.zeros(img.shape[:2] + (4,), np.uint16)
    img16[..., 1:] = img.astype(np.uint16) * 100 + 500
    path = tmp_path / "16bit.glb"
    path.write_bytes(export_glb(map_textures(img16, model, CAM, zbuffer=rc)))
    out.append(path)
    return out


def test_validator_reports_no_errors(tmp_path, validator):
    paths = _glbs(tmp_path)
    rc, report = validator(paths)
    results = {Path(r["file"]).name: r for r in report["results"]}
    assert set(results) == {p.name for p in paths}
    for name, r in results.items():
        bad = [m for m in r["messages"] if m["severity"] in ("error", "warning")]
        assert r["errors"] == 0 and r["warnings"] == 0, (name, bad)
    assert rc == 0


def test_validator_catches_a_broken_file(tmp_path, validator):
    good = _glbs(tmp_path)[0]
    data = bytearray(good.read_bytes())
    # Corrupt the declared POSITION max of the first accessor: an error the validator must see.
    text = data.decode("latin-1")
    i = text.index('"max":[') + len('"max":[')
    data[i] = ord("-") if data[i] != ord("-") else ord("9")
    bad = tmp_path / "broken.glb"
    bad.write_bytes(bytes(data))
    rc, report = validator([bad])
    assert rc == 1 and report["results"][0]["errors"] > 0
