"""`make demo`: a simulated Ellip-1.0 flight in the lockstep simulator, its metrics and its plot."""

from __future__ import annotations

import sys
from pathlib import Path

from .cli import main as sim_main


def main(argv: list[str] | None = None) -> int:
    out = Path("out")
    out.mkdir(exist_ok=True)
    args = [
        "run",
        "--scenario",
        "ellip",
        "--offset",
        "1.0",
        "--camera",
        "rendered",
        "--duration",
        "60",
        "--plot",
        str(out / "demo.png"),
        "--log",
        str(out / "demo-log.csv"),
    ]
    code = sim_main(args + list(argv or []))
    if code == 0:
        print(f"plot: {out / 'demo.png'}   flight log: {out / 'demo-log.csv'}")
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
