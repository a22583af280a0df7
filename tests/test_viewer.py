"""GET /viewer: the page and its assets over HTTP, the committed bundle against its sources, and the
page itself in headless Chromium drawing a textured glb made here (checked from the screenshot).

The browser tests need Debian's chromium (``apt-get install -y chromium``) and node with the
viewer's packages (``npm ci --prefix viewer``, which brings playwright-core and esbuild); without
them they skip and say so.
"""
from __future__ import annotations

import base64
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path
from urllib.parse import quote

import cv2
import numpy as np
import pytest

from .conftest import ARTIFACTS, ROOT

VIEWER = ROOT / "viewer"
BUNDLE = ROOT / "service" / "static" / "viewer"
SHOT_SCRIPT = ROOT / "tests" / "browser" / "screenshot.mjs"
CHROMIUM = Path(os.environ.get("SIDEVIEW_CHROMIUM", "/usr/bin/chromium"))
BACKGROUND_RGB = (0x1E, 0x22, 0x28)  # viewer/src/main.js BACKGROUND

RED = (220, 40, 40)
BLUE = (40, 70, 230)


# --- a small textured glb, written the way CONVENTIONS.md describes /texture's answer ---------------

def checker_png(cells: int = 8, cell_px: int = 8) -> bytes:
    """A red and blue checkerboard, PNG-encoded."""
    ij = np.indices((cells * cell_px, cells * cell_px)) // cell_px
    rgb = np.where(((ij[0] + ij[1]) % 2 == 0)[..., None], RED, BLUE).astype(np.uint8)
    ok, buf = cv2.imencode(".png", rgb[:, :, ::-1])
    assert ok
    return buf.tobytes()


def box_arrays(lo, hi):
    """Positions, normals, uvs and uint16 indices of the axis-aligned box ``lo``..``hi``.

    Each face has its own four corners, so that each carries the whole texture, counter-clockwise
    seen from outside (glTF's front faces).
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    quads, normals = [], []
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3  # cyclic, so u x v points along +axis
        for side in (0, 1):
            quad = np.zeros((4, 3))
            quad[:, axis] = side
            quad[:, u] = [0, 1, 1, 0]
            quad[:, v] = [0, 0, 1, 1]
            quads.append(quad if side else quad[::-1])  # the -axis face turns the other way
            normals.append(np.eye(3)[axis] * (1 if side else -1))
    positions = (lo + np.concatenate(quads) * (hi - lo)).astype(np.float32)
    normals = np.repeat(normals, 4, axis=0).astype(np.float32)
    uvs = np.tile([[0, 1], [1, 1], [1, 0], [0, 0]], (6, 1)).astype(np.float32)
    indices = (np.arange(6)[:, None] * 4 + [0, 1, 2, 0, 2, 3]).reshape(-1).astype(np.uint16)
    return positions, normals, uvs, indices


#: The faces of :func:`box_arrays`, in glTF axes (+X east, +Y up, +Z south).
WEST, EAST, BOTTOM, ROOF, NORTH, SOUTH = range(6)


def write_glb(path: Path, buildings: list[dict], origin=(1000.0, 2000.0, 0.0)) -> dict:
    """Write ``buildings`` as a glb the way /texture does (one mesh per building, extras).

    A building is a dict: ``name``, ``lo`` and ``hi`` corners in model metres, ``face_ids`` and
    ``visible_fraction`` (one number, or one per face), and optionally ``textured``, the box faces
    that carry the checker image (default all); the others go into a second, untextured grey
    primitive, like the faces /texture's image did not see. Model (X, Y, Z) goes to glTF
    (X - ox, Z - oz, -(Y - oy)) (CONVENTIONS.md). Returns the expected statistics of the page:
    buildings, faces, triangles, mean visible fraction over faces.
    """
    ox, oy, oz = origin

    def to_gltf(p):
        return (p[0] - ox, p[2] - oz, -(p[1] - oy))

    blob = bytearray()
    views, accessors, meshes, nodes = [], [], [], []

    def add_view(data: bytes, target: int | None = None) -> int:
        while len(blob) % 4:
            blob.append(0)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data),
                      **({"target": target} if target else {})})
        blob.extend(data)
        return len(views) - 1

    def add_accessor(arr: np.ndarray, kind: str, ctype: int, target: int, bounds=False) -> int:
        acc = {"bufferView": add_view(arr.tobytes(), target), "componentType": ctype,
               "count": len(arr), "type": kind}
        if bounds:
            acc["min"], acc["max"] = arr.min(0).tolist(), arr.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    weighted = weight = 0.0
    for b in buildings:
        a, c = np.array(to_gltf(b["lo"])), np.array(to_gltf(b["hi"]))
        pos, nrm, uv, idx = box_arrays(np.minimum(a, c), np.maximum(a, c))
        vf = b["visible_fraction"]
        vfs = np.broadcast_to(vf, 6)
        weighted, weight = weighted + vfs.sum(), weight + 6
        textured = set(b.get("textured", range(6)))
        primitives = []
        for faces, material in (sorted(textured), 0), (sorted(set(range(6)) - textured), 1):
            if not faces:
                continue
            verts = (np.asarray(faces)[:, None] * 4 + np.arange(4)).reshape(-1)
            attributes = {"POSITION": add_accessor(pos[verts], "VEC3", 5126, 34962, bounds=True),
                          "NORMAL": add_accessor(nrm[verts], "VEC3", 5126, 34962)}
            if material == 0:
                attributes["TEXCOORD_0"] = add_accessor(uv[verts], "VEC2", 5126, 34962)
            local = (np.arange(len(faces))[:, None] * 4 + [0, 1, 2, 0, 2, 3]).reshape(-1)
            primitives.append({
                "attributes": attributes,
                "indices": add_accessor(local.astype(np.uint16), "SCALAR", 5123, 34963),
                "material": material,
                "extras": {"face_ids": [b["face_ids"][f] for f in faces],
                           "visible_fraction": vf if np.isscalar(vf) else [vf[f] for f in faces],
                           "pixels_per_metre": 5.0},
            })
        meshes.append({"name": b["name"], "primitives": primitives})
        nodes.append({"name": b["name"], "mesh": len(meshes) - 1})
    image_view = add_view(checker_png())
    gltf = {
        "asset": {"version": "2.0", "generator": "sideview tests/test_viewer.py"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(nodes))), "extras": {"origin": list(origin)}}],
        "nodes": nodes, "meshes": meshes, "accessors": accessors, "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
        "images": [{"bufferView": image_view, "mimeType": "image/png"}],
        # Nearest filtering keeps the checker colours pure in the screenshot.
        "samplers": [{"magFilter": 9728, "minFilter": 9728}],
        "textures": [{"sampler": 0, "source": 0}],
        "materials": [
            {"name": "imagery", "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1.0}},
            {"name": "unseen", "pbrMetallicRoughness": {
                "baseColorFactor": [0.2, 0.2, 0.2, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0}},
        ],
    }
    js = json.dumps(gltf).encode()
    js += b" " * (-len(js) % 4)
    blob.extend(b"\0" * (-len(blob) % 4))
    body = (struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(blob), 0x004E4942) + bytes(blob))
    path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    return {"buildings": len(buildings), "faces": 6 * len(buildings), "triangles": 12 * len(buildings),
            "meshes": sum(len(m["primitives"]) for m in meshes),
            "visibleFraction": float(weighted / weight)}


#: Three buildings in a row along X (east), of different heights; visible_fraction given both ways
#: the contract allows: one number per primitive, or one per face.
BUILDINGS = [
    {"name": "block-A", "lo": (1000, 2000, 0), "hi": (1012, 2010, 9),
     "face_ids": list(range(0, 6)), "visible_fraction": 0.5},
    {"name": "block-B", "lo": (1016, 2000, 0), "hi": (1026, 2012, 15),
     "face_ids": list(range(6, 12)), "visible_fraction": [1.0, 1.0, 0.5, 0.5, 0.0, 0.0]},
    {"name": "block-C", "lo": (1030, 1998, 0), "hi": (1040, 2008, 6),
     "face_ids": list(range(12, 18)), "visible_fraction": 1.0},
]


#: The same, but the image saw only roofs and west walls, as a tile east of its nadir does.
WEST_SEEN = [{**b, "textured": [WEST, ROOF]} for b in BUILDINGS]


@pytest.fixture(scope="module")
def glb(tmp_path_factory):
    path = tmp_path_factory.mktemp("viewer") / "boxes.glb"
    expected = write_glb(path, BUILDINGS)
    return path, expected


@pytest.fixture(scope="module")
def west_glb(tmp_path_factory):
    path = tmp_path_factory.mktemp("viewer") / "west.glb"
    expected = write_glb(path, WEST_SEEN)
    return path, expected


def view_direction(azimuth_deg_from_east_towards_south: float, elevation_deg: float = 35.0):
    """The unit vector in glTF axes from the model towards a camera at this azimuth and elevation."""
    az, el = np.radians(azimuth_deg_from_east_towards_south), np.radians(elevation_deg)
    return np.array([np.cos(el) * np.cos(az), np.sin(el), np.cos(el) * np.sin(az)])


# --- HTTP ------------------------------------------------------------------------------------------

def test_page_and_assets_are_served(client):
    r = client.get("/viewer", params={"src": "/jobs/x/result"})
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in r.headers["content-security-policy"]
    assert 'src="viewer/main.js"' in r.text and 'href="viewer/style.css"' in r.text
    js = client.get("/viewer/main.js")
    assert js.status_code == 200 and "javascript" in js.headers["content-type"]
    assert len(js.content) > 100_000  # three.js is in the bundle, not fetched from elsewhere
    assert client.get("/viewer/style.css").headers["content-type"].startswith("text/css")
    # Revalidation: the ETag gives a 304 without a body.
    again = client.get("/viewer/main.js", headers={"If-None-Match": js.headers["etag"]})
    assert again.status_code == 304 and again.content == b""
    assert client.head("/viewer").status_code == 200


def test_slash_redirects_keeping_the_query(client):
    r = client.get("/viewer/", params={"src": "/jobs/a/result"}, follow_redirects=False)
    assert r.status_code == 308
    assert r.headers["location"] == "../viewer?src=%2Fjobs%2Fa%2Fresult"


@pytest.mark.parametrize("path", ["/viewer/nope.js", "/viewer/..%2Fviewer.py", "/viewer/%2E%2E/viewer.py",
                                  "/viewer//etc/passwd"])
def test_nothing_outside_the_bundle_is_served(client, path):
    r = client.get(path)
    assert r.status_code == 404
    assert r.headers["content-type"] == "application/problem+json"


def test_viewer_is_not_in_the_openapi_document(client):
    assert not [p for p in client.get("/openapi.json").json()["paths"] if p.startswith("/viewer")]


# --- the committed bundle is the build of the sources ----------------------------------------------

def _need_node_packages(*packages: str) -> None:
    if shutil.which("node") is None:
        pytest.skip("node is not installed (apt-get install -y nodejs npm)")
    for p in packages:
        if not (VIEWER / "node_modules" / p).is_dir():
            pytest.skip(f"viewer/node_modules/{p} is missing: run `npm ci --prefix viewer`")


def test_committed_bundle_matches_a_fresh_build(tmp_path):
    _need_node_packages("esbuild", "three")
    out = tmp_path / "viewer"
    subprocess.run(["node", str(VIEWER / "build.mjs"), "--outdir", str(out)], check=True,
                   capture_output=True, timeout=120)
    built = sorted(p.name for p in out.iterdir())
    committed = sorted(p.name for p in BUNDLE.iterdir())
    assert built == committed
    stale = [n for n in built if (out / n).read_bytes() != (BUNDLE / n).read_bytes()]
    assert not stale, f"service/static/viewer is stale ({stale}): run `npm run --prefix viewer build`"


# --- the page in headless Chromium -----------------------------------------------------------------

@pytest.fixture(scope="session")
def browser():
    """Skip unless node, playwright-core and chromium are here (asked for before ``server``, so
    that a machine without them does not start a server for nothing)."""
    _need_node_packages("playwright-core")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install -y chromium, or set SIDEVIEW_CHROMIUM)")


def run_browser(actions: list[str], timeout_ms: int = 45000) -> dict:
    """Run tests/browser/screenshot.mjs with ``actions`` (--goto/--file/--drop/--shot ...)."""
    cmd = ["node", str(SHOT_SCRIPT), "--timeout-ms", str(timeout_ms), "--chromium", str(CHROMIUM),
           *actions]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120 + timeout_ms / 1000)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def page(browser, server, glb, west_glb, tmp_path_factory):
    """One browser session through everything the page takes, a screenshot after each step.

    One page load serves three models in turn (picked, dropped, a bad file): that also shows that a
    model replaces the one before. Returns {step name: {path, state, timedOut}} and the requests.
    """
    ARTIFACTS.mkdir(exist_ok=True)
    tmp = tmp_path_factory.mktemp("viewer-shots")
    bad = tmp / "notes.glb"
    bad.write_bytes(b"PK\x03\x04 a zip, not a glb")
    data_url = "data:model/gltf-binary;base64," + base64.b64encode(glb[0].read_bytes()).decode()
    viewer = server.url + "/viewer"
    steps = {
        "boxes": ["--goto", viewer, "--file", str(glb[0])],
        "west": ["--drop", str(west_glb[0])],
        "bad": ["--file", str(bad)],
        "data": ["--goto", f"{viewer}?src={quote(data_url, safe='')}"],
        "cross-origin": ["--goto", f"{viewer}?src={quote('http://example.invalid/model.glb', safe='')}"],
        "missing": ["--goto", f"{viewer}?src=/jobs/0123456789abcdef0123456789abcdef/result"],
    }
    shots = {name: (ARTIFACTS if name in ("boxes", "west") else tmp) / f"viewer-{name}.png"
             for name in steps}
    result = run_browser([a for name, acts in steps.items() for a in (*acts, "--shot", str(shots[name]))])
    by_name = dict(zip(steps, result["shots"]))
    assert len(by_name) == len(steps), result
    return by_name, result


def colour_fraction(rgb: np.ndarray, colour, tol: float = 0.12) -> float:
    """Fraction of pixels whose chromaticity is within ``tol`` of ``colour``'s, however lit.

    Lighting scales a texel's RGB; chromaticity (r, g, b) / (r + g + b) stays, so this finds the
    checker colours on sunlit roofs and on walls in shade alike.
    """
    px = rgb.reshape(-1, 3).astype(np.float64)
    s = px.sum(1, keepdims=True)
    ok = s[:, 0] > 60  # too dark to tell a hue
    chroma = px / np.maximum(s, 1)
    target = np.asarray(colour, float) / sum(colour)
    return float((ok & (np.abs(chroma - target).max(1) < tol)).mean())


@pytest.mark.parametrize("step, model, azimuth", [
    ("boxes", "glb", 45.0),        # picked; every face textured: the fallback view from the SE
    ("west", "west_glb", 180.0),   # dropped; roofs and west walls seen: the view from the west
])
def test_page_draws_the_textured_buildings(page, request, step, model, azimuth):
    shot = page[0][step]
    expected = request.getfixturevalue(model)[1]
    state = shot["state"]
    assert not shot["timedOut"], page[1]
    assert state["error"] is None, page[1]
    assert state["ready"] is True
    # "meshes" counts what is drawn: the second model replaced the first, nothing is left over.
    for key in ("meshes", "buildings", "faces", "triangles"):
        assert state[key] == expected[key], key
    assert state["visibleFraction"] == pytest.approx(expected["visibleFraction"], abs=1e-9)
    assert expected["visibleFraction"] == pytest.approx(12 / 18)
    np.testing.assert_allclose(state["viewDirection"], view_direction(azimuth), atol=1e-6)

    rgb = cv2.imread(shot["path"])[:, :, ::-1]
    assert rgb.shape[:2] == (700, 1000)
    # The overlay covers the top-left corner: judge the rest of the canvas.
    view = rgb[:, 360:]
    drawn = (np.abs(view.astype(int) - BACKGROUND_RGB).max(axis=2) > 6).mean()
    assert 0.15 < drawn < 0.9, f"{drawn:.1%} of the view is drawn"
    red, blue = colour_fraction(view, RED), colour_fraction(view, BLUE)
    assert red > 0.03 and blue > 0.03, (red, blue)
    # A checkerboard: about as much of each colour.
    assert 0.5 < red / blue < 2.0, (red, blue)
    # The first view shows what the image saw, not the grey of the faces it did not see (from
    # the south-east, the west_glb would show its roofs only: about a third of what is drawn).
    assert (red + blue) / drawn > 0.75, (red, blue, drawn)


def test_page_loads_a_data_url(page, glb):
    state = page[0]["data"]["state"]
    assert state["error"] is None, page[1]
    assert state["ready"] and state["buildings"] == glb[1]["buildings"]


def test_page_reports_a_file_that_is_not_gltf(page):
    state = page[0]["bad"]["state"]
    assert state["ready"] is False
    assert "not a glTF file" in state["error"], state


@pytest.mark.parametrize("step, message", [("cross-origin", "only same-origin"), ("missing", "HTTP 404")])
def test_page_reports_sources_it_cannot_show(page, step, message):
    shot = page[0][step]
    assert not shot["timedOut"], page[1]
    assert shot["state"]["ready"] is False
    assert message in shot["state"]["error"], shot["state"]


def test_page_asks_nothing_of_other_origins(page, server):
    """No CDN, no fonts, no telemetry: the page works offline (and the cross-origin src was not
    even asked for)."""
    requests = page[1]["requests"]
    assert any(u.endswith("/viewer/main.js") for u in requests)
    elsewhere = [u for u in requests if not u.startswith((server.url + "/", "data:", "blob:"))]
    assert not elsewhere, elsewhere


# --- a real texture job's result, by its URL --------------------------------------------------------

def test_page_shows_a_texture_job_result(browser, server, client, tmp_path):
    """``/viewer?src=/jobs/{id}/result`` on a real job: the page waits out the job's 409s (the
    first one is made sure of by the browser script), then draws /texture's glb, and its figures
    are those of the glb's extras."""
    from pipeline.dxf import export_dxf
    from pipeline.simulate import simulate_scene

    from .conftest import png_bytes

    scene = simulate_scene(5, size=(512, 512), offset=(2600.0, 300.0), n_buildings=6)
    cam = scene.camera
    camera = {"focal_px": cam.focal_px, "center": list(cam.center), "u0": cam.u0, "v0": cam.v0}
    r = client.post("/jobs/texture", data={"camera": json.dumps(camera)}, files={
        "image": ("tile.png", png_bytes(scene.image_rgb), "image/png"),
        "model": ("model.dxf", export_dxf(scene.model, "3dface"), "application/dxf")})
    assert r.status_code == 202, r.text
    src = f"/jobs/{r.json()['id']}/result"

    out = ARTIFACTS / "viewer-texture-job.png"
    result = run_browser(["--busy", "1", "--goto", f"{server.url}/viewer?src={quote(src, safe='')}",
                          "--shot", str(out)], timeout_ms=90000)
    state = result["shots"][0]["state"]
    assert state["error"] is None and state["ready"], result
    assert sum(u.endswith(src) for u in result["requests"]) >= 2, result["requests"]  # asked again

    glb = client.get(src)
    assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
    clen = struct.unpack("<I", glb.content[12:16])[0]
    doc = json.loads(glb.content[20:20 + clen])
    extras = [p["extras"] for m in doc["meshes"] for p in m["primitives"]]
    fractions = [v for e in extras for v in e["visible_fraction"]]
    assert state["buildings"] == len(doc["meshes"]) == len(scene.model.buildings)
    assert state["faces"] == len(fractions) == len(scene.model.faces)
    assert state["visibleFraction"] == pytest.approx(np.mean(fractions), abs=1e-9)

    # The tile is east and south of its nadir: it saw west and north walls, the view comes from there.
    x, _, z = state["viewDirection"]
    assert x < 0 and z < 0, state["viewDirection"]
    # Imagery is drawn, not only flat faces: inside the drawn area (less its outlines) the
    # Laplacian finds the facades' detail. Untextured boxes give 3 % here, this scene 34 %.
    view = cv2.imread(str(out))[:, 360:]
    drawn = (np.abs(view[:, :, ::-1].astype(int) - BACKGROUND_RGB).max(axis=2) > 6).astype(np.uint8)
    inner = cv2.erode(drawn, np.ones((7, 7), np.uint8)).astype(bool)
    detail = np.abs(cv2.Laplacian(cv2.cvtColor(view, cv2.COLOR_BGR2GRAY).astype(np.float32), cv2.CV_32F))
    assert drawn.mean() > 0.1, drawn.mean()
    assert (detail[inner] > 10).mean() > 0.12, (detail[inner] > 10).mean()
