"""Write or check ``openapi/openapi.json`` against what the app generates.

    python -m service.openapi --write openapi/openapi.json
    python -m service.openapi --check openapi/openapi.json   # exit 1 when they differ
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def generate() -> str:
    from .app import app

    return json.dumps(app.openapi(), indent=2, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", type=Path)
    g.add_argument("--check", type=Path)
    args = ap.parse_args(argv)
    text = generate()
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(text)
        print(f"wrote {args.write}")
        return 0
    current = args.check.read_text() if args.check.exists() else ""
    if current != text:
        print(f"{args.check} is out of date with the app: run `make openapi` and commit it", file=sys.stderr)
        return 1
    print(f"{args.check} matches the app")
    return 0


if __name__ == "__main__":
    sys.exit(main())
