"""GET /viewer: a page that shows a textured glb (a /texture answer or a job's result) in 3D.

The page is a static bundle built from ``viewer/`` (``npm ci --prefix viewer && npm run --prefix
viewer build``) into ``service/static/viewer``, which is committed so that the service needs no
node. It loads nothing from elsewhere; a Content-Security-Policy holds it to this origin.

- ``GET /viewer`` (``?src=/jobs/{id}/result`` or any same-origin or ``data:`` URL of a .glb) the page;
- ``GET /viewer/{asset}`` its script and style sheet.

Both are left out of the OpenAPI document: they are a page for people, not part of the API.
"""
from __future__ import annotations

import os
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import RedirectResponse, Response
from starlette.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parent / "static" / "viewer"

#: Only this origin: scripts and styles from the bundle, the glb by fetch (same origin, data:), its
#: textures as the blob: URLs that three.js's GLTFLoader makes of the glb's embedded images.
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self' data: blob:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)

_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    # The asset names carry no content hash: have the browser revalidate (ETag, 304) every time.
    "Cache-Control": "no-cache",
}

# Starlette's StaticFiles does the file serving: no escaping the directory, ETag and 304s.
_static = StaticFiles(directory=STATIC_DIR, check_dir=False)

router = APIRouter(tags=["viewer"], include_in_schema=False)


async def _serve(path: str, request: Request) -> Response:
    """The file ``path`` of the bundle (a 404 problem when absent), with the page's headers."""
    response = await _static.get_response(os.path.normpath(path), request.scope)
    response.headers.update(_HEADERS)
    return response


@router.api_route("/viewer", methods=["GET", "HEAD"], summary="3D viewer of a textured glb")
async def viewer_page(request: Request) -> Response:
    return await _serve("index.html", request)


@router.get("/viewer/", summary="Redirect to /viewer")
async def viewer_slash(request: Request) -> Response:
    # The page's asset URLs are relative to /viewer (so that a path prefix keeps working).
    query = request.url.query
    return RedirectResponse("../viewer" + (f"?{query}" if query else ""), status_code=308)


@router.api_route("/viewer/{path:path}", methods=["GET", "HEAD"],
                  summary="The viewer's script and style sheet")
async def viewer_asset(path: str, request: Request) -> Response:
    return await _serve(path, request)
