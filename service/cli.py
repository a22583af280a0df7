"""Batch command line: the service's work over files or folders of tiles, in-process (no HTTP).

    python -m service.cli features TILE_OR_DIR... [--params JSON|@file] [--geojson] [--out DIR]
    python -m service.cli match    TILE_OR_DIR... --model M.dxf --camera CAM.json [--params ...] [--out DIR]
    python -m service.cli texture  TILE_OR_DIR... --model M.dxf --camera CAM.json [--params ...] [--out DIR]

Each tile gives one output file, ``DIR/<tile stem>.<kind>.<json|geojson|glb>``, exactly the body
the HTTP endpoint would answer (``work.run``, the same code). A folder means the tiles directly in
it (``.png``, ``.jpg``, ``.jpeg``, ``.tif``, ``.tiff``). A progress bar goes to stderr; a summary
ends the run. Exit status: 0 when every tile succeeded, 1 when any failed, 2 for a usage error.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

TILE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
EXTENSIONS = {"application/json": ".json", "application/geo+json": ".geojson", "model/gltf-binary": ".glb"}
BAR_WIDTH = 30


class UsageError(Exception):
    """Bad arguments: exit status 2, before any tile is processed."""


@dataclass
class Outcome:
    tile: Path
    output: Path | None = None
    error: str | None = None
    seconds: float = 0.0


def find_tiles(paths: list[str]) -> list[Path]:
    """Files as given, folders expanded to the tiles directly in them (sorted); no duplicates."""
    tiles: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            tiles += sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in TILE_SUFFIXES)
        elif p.is_file():
            tiles.append(p)
        else:
            raise UsageError(f"{p}: no such file or folder")
    seen: set[Path] = set()
    unique = []
    for t in tiles:
        if t.resolve() not in seen:
            seen.add(t.resolve())
            unique.append(t)
    if not unique:
        raise UsageError(f"no tiles ({', '.join(TILE_SUFFIXES)}) in {' '.join(paths)}")
    stems = [t.stem for t in unique]
    dupes = sorted({s for s in stems if stems.count(s) > 1})
    if dupes:
        raise UsageError(f"several tiles named {dupes}: their outputs would overwrite each other; "
                         "run them separately with different --out folders")
    return unique


def json_arg(text: str | None, what: str) -> Any:
    """Inline JSON, ``@file`` or a path to a JSON file."""
    if text is None:
        return None
    if text.startswith("@") or (not text.lstrip().startswith(("{", "[")) and Path(text).is_file()):
        path = Path(text[1:] if text.startswith("@") else text)
        try:
            text = path.read_text()
        except OSError as exc:
            raise UsageError(f"--{what}: {exc}") from None
    try:
        return json.loads(text)
    except ValueError as exc:
        raise UsageError(f"--{what} is not valid JSON: {exc}") from None


class Bar:
    """A plain progress bar on stderr: redrawn in place on a terminal, one line per tile otherwise."""

    def __init__(self, total: int, stream: TextIO, quiet: bool = False):
        self.total, self.stream, self.quiet = total, stream, quiet
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.done = self.failed = 0
        self.current = ""
        self._lock = threading.Lock()

    def _line(self) -> str:
        filled = int(BAR_WIDTH * self.done / max(self.total, 1))
        return (f"[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {self.done}/{self.total}"
                f"{f' ({self.failed} failed)' if self.failed else ''} {self.current}")

    def stage(self, tile: Path, stage: str, fraction: float) -> None:
        if self.quiet or not self.tty:
            return
        with self._lock:
            self.current = f"{tile.name}: {stage} {fraction:.0%}"
            self.stream.write("\r\033[K" + self._line())
            self.stream.flush()

    def finished(self, outcome: Outcome) -> None:
        with self._lock:
            self.done += 1
            self.failed += outcome.error is not None
            if self.quiet:
                return
            status = f"FAILED: {outcome.error}" if outcome.error else f"-> {outcome.output}"
            self.current = ""
            if self.tty:
                self.stream.write(f"\r\033[K{outcome.tile.name} {status}\n" + self._line())
            else:
                self.stream.write(f"[{self.done}/{self.total}] {outcome.tile} {status} ({outcome.seconds:.2f} s)\n")
            self.stream.flush()

    def close(self) -> None:
        if self.tty and not self.quiet:
            self.stream.write("\n")
            self.stream.flush()


def process(kind: str, tile: Path, out_dir: Path, model: bytes | None, camera: Any, params: dict,
            accept: str, bar: Bar) -> Outcome:
    """One tile: ``work.run`` and an atomic write of its body (a failed tile leaves no file)."""
    from pipeline.errors import SideviewError

    from . import work

    t0 = time.perf_counter()
    outcome = Outcome(tile)
    try:
        image = tile.read_bytes()
        body, media_type = work.run(kind, image, model, camera, params, accept=accept,
                                    progress=lambda s, f: bar.stage(tile, s, f))
        out = out_dir / f"{tile.stem}.{kind}{EXTENSIONS.get(media_type, '.bin')}"
        tmp = out.with_name(f".{out.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_bytes(body)
        tmp.replace(out)  # readers never see half a file
        outcome.output = out
    except SideviewError as exc:  # the input's fault: the same message the HTTP API would give
        outcome.error = f"{getattr(exc, 'title', type(exc).__name__)}: {exc}"
    except OSError as exc:
        outcome.error = f"I/O error: {exc}"
    except Exception as exc:  # a bug: say so, carry on with the other tiles
        outcome.error = f"internal error: {type(exc).__name__}: {exc}"
    outcome.seconds = time.perf_counter() - t0
    return outcome


def build_parser() -> argparse.ArgumentParser:
    from .work import KINDS

    ap = argparse.ArgumentParser(prog="python -m service.cli", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="kind", required=True, metavar="|".join(KINDS))
    for kind in KINDS:
        needs_model = kind != "features"  # the HTTP endpoints' rule
        p = sub.add_parser(kind, help=f"what POST /{kind} answers, for every tile")
        p.add_argument("tiles", nargs="+", metavar="TILE_OR_DIR")
        if needs_model:
            p.add_argument("--model", required=True, type=Path, help="the city model (DXF)")
            p.add_argument("--camera", required=True, help="camera JSON: inline, @file or a path")
        p.add_argument("--params", default=None, help="params JSON object: inline, @file or a path")
        if kind == "features":
            p.add_argument("--geojson", action="store_true", help="write RFC 7946 GeoJSON instead of JSON")
        p.add_argument("--out", type=Path, default=Path("."), help="output folder (created; default .)")
        p.add_argument("--jobs", type=int, default=1, help="tiles computed at once (default 1)")
        p.add_argument("--quiet", action="store_true", help="no progress, only the summary")
    return ap


def main(argv: list[str] | None = None, stderr: TextIO | None = None) -> int:
    stderr = stderr or sys.stderr
    args = build_parser().parse_args(argv)
    try:
        tiles = find_tiles(args.tiles)
        params = json_arg(args.params, "params") or {}
        if not isinstance(params, dict):
            raise UsageError("--params must be a JSON object")
        model = camera = None
        if hasattr(args, "model"):
            try:
                model = args.model.read_bytes()
            except OSError as exc:
                raise UsageError(f"--model: {exc}") from None
            camera = json_arg(args.camera, "camera")
        if args.jobs < 1:
            raise UsageError("--jobs must be at least 1")
        args.out.mkdir(parents=True, exist_ok=True)
    except (UsageError, OSError) as exc:
        print(f"error: {exc}", file=stderr)
        return 2
    accept = "application/geo+json" if getattr(args, "geojson", False) else "application/json"

    bar = Bar(len(tiles), stderr, quiet=args.quiet)
    t0 = time.perf_counter()

    def one(tile: Path) -> Outcome:
        outcome = process(args.kind, tile, args.out, model, camera, params, accept, bar)
        bar.finished(outcome)
        return outcome

    if args.jobs == 1:
        outcomes = [one(t) for t in tiles]
    else:
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            outcomes = list(pool.map(one, tiles))
    bar.close()

    failed = [o for o in outcomes if o.error]
    print(f"{args.kind}: {len(tiles)} tile(s), {len(tiles) - len(failed)} succeeded, {len(failed)} failed "
          f"in {time.perf_counter() - t0:.1f} s; outputs in {args.out}", file=stderr)
    for o in failed:
        print(f"  FAILED {o.tile}: {o.error}", file=stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
