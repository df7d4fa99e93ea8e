"""Regenerate the compressed FloorPlan227 test fixture from an AI2-THOR v1 offline data folder.

Usage: python tests/data/make_fixture.py SOURCE

SOURCE is the ``thor_v1_offline_data`` folder (the one holding ``FloorPlan227/``). The four
scene files are gzipped whole (level 9, no name or time in the header, so the output is
reproducible) into ``tests/data/thor_v1_offline_data/FloorPlan227/<name>.json.gz``; each
copy is checked to decompress to the original bytes, and the originals' sha256 are printed.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
from pathlib import Path

SCENE = "FloorPlan227"
FILES = ("graph.json", "grid.json", "objects_bb.json", "visible_object_map.json")
TARGET = Path(__file__).resolve().parent / "thor_v1_offline_data" / SCENE


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path, help="the thor_v1_offline_data folder")
    source = parser.parse_args().source / SCENE
    TARGET.mkdir(parents=True, exist_ok=True)
    for name in FILES:
        original = (source / name).read_bytes()
        packed = gzip.compress(original, compresslevel=9, mtime=0)
        if gzip.decompress(packed) != original:
            raise SystemExit(f"{name}: the compressed copy does not round-trip")
        (TARGET / f"{name}.gz").write_bytes(packed)
        digest = hashlib.sha256(original).hexdigest()
        print(f"{digest}  {name}  ({len(original)} bytes -> {len(packed)} bytes)")


if __name__ == "__main__":
    main()
