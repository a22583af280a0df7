"""``python -m service.cli``: a folder of synthetic tiles in, one output per tile, a summary and
an exit status that says whether every tile succeeded."""
from __future__ import annotations

import io
import json
import os
import subprocess
import sys

import pytest

from service import cli, work

from .conftest import ROOT, png_bytes, rectangles_image


def without_timings(body: dict) -> dict:
    body = {k: v for k, v in body.items() if k != "timings_ms"}
    if "properties" in body:
        body["properties"] = {k: v for k, v in body["properties"].items() if k != "timings_ms"}
    return body


@pytest.fixture()
def tiles(tmp_path):
    d = tmp_path / "tiles"
    d.mkdir()
    imgs = {}
    for i, angle in enumerate((0.0, 15.0, 30.0)):
        data = png_bytes(rectangles_image(angle_deg=angle, seed=i))
        (d / f"tile{i}.png").write_bytes(data)
        imgs[f"tile{i}"] = data
    (d / "notes.txt").write_text("not a tile")  # ignored: not an image suffix
    return d, imgs


def test_a_folder_of_three_tiles_gives_three_outputs_equal_to_the_api_body(tiles, tmp_path):
    d, imgs = tiles
    out = tmp_path / "out"
    err = io.StringIO()
    rc = cli.main(["features", str(d), "--out", str(out), "--params", '{"min_length": 12}'], stderr=err)
    assert rc == 0, err.getvalue()
    files = sorted(p.name for p in out.iterdir())
    assert files == ["tile0.features.json", "tile1.features.json", "tile2.features.json"]
    for stem, data in imgs.items():
        got = json.loads((out / f"{stem}.features.json").read_text())
        body, media = work.run("features", data, None, None, {"min_length": 12})
        assert media == "application/json"
        assert without_timings(got) == without_timings(json.loads(body))
        assert len(got["lines"]) >= 4
    text = err.getvalue()
    assert "3 tile(s), 3 succeeded, 0 failed" in text
    assert text.count("[") >= 3  # one progress line per tile (stderr is not a terminal here)


def test_a_bad_tile_fails_alone_and_the_exit_status_says_so(tiles, tmp_path):
    d, _ = tiles
    (d / "tile1.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40)  # undecodable
    out = tmp_path / "out"
    err = io.StringIO()
    rc = cli.main(["features", str(d), "--out", str(out), "--geojson", "--jobs", "2"], stderr=err)
    assert rc == 1
    assert sorted(p.name for p in out.iterdir()) == ["tile0.features.geojson", "tile2.features.geojson"]
    assert json.loads((out / "tile0.features.geojson").read_text())["type"] == "FeatureCollection"
    text = err.getvalue()
    assert "3 tile(s), 2 succeeded, 1 failed" in text
    assert "FAILED" in text and "tile1.png" in text and "Undecodable image" in text


def test_usage_errors_exit_2_before_any_work(tiles, tmp_path):
    d, _ = tiles
    err = io.StringIO()
    assert cli.main(["features", str(tmp_path / "missing")], stderr=err) == 2
    assert "no such file" in err.getvalue()
    assert cli.main(["features", str(d), "--params", "{not json"], stderr=io.StringIO()) == 2
    assert cli.main(["features", str(d), "--params", "[1]"], stderr=io.StringIO()) == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["features", str(empty)], stderr=io.StringIO()) == 2
    with pytest.raises(SystemExit) as e:  # match needs --model and --camera
        cli.main(["match", str(d)], stderr=io.StringIO())
    assert e.value.code == 2


def test_the_real_command_line(tiles, tmp_path):
    d, _ = tiles
    out = tmp_path / "cli-out"
    r = subprocess.run([sys.executable, "-m", "service.cli", "features", str(d / "tile0.png"), str(d / "tile2.png"),
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert r.returncode == 0, r.stderr
    assert "2 tile(s), 2 succeeded, 0 failed" in r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["tile0.features.json", "tile2.features.json"]
    assert r.stdout == ""  # stdout stays clean for scripting
