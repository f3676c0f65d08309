"""Write the MQTT payload schemas (companion/schemas/*.json) from their models: ``python -m companion.schemas``.

``--check`` writes nothing and exits 1 when a committed file differs from what the models generate.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.schemas import SCHEMA_NAMES, schema_text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m companion.schemas", description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare the committed files with the models")
    args = ap.parse_args(argv)
    here = Path(__file__).resolve().parent
    stale = []
    for name in SCHEMA_NAMES:
        path = here / f"{name}.json"
        text = schema_text(name)
        current = path.read_text(encoding="utf-8") if path.is_file() else None
        if current == text:
            continue
        stale.append(path)
        if not args.check:
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path}")
    if args.check and stale:
        print(f"stale (run python -m companion.schemas): {', '.join(str(p) for p in stale)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
