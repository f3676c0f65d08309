"""Mutation testing of the flight-critical modules (docs/testing.md): run mutmut over each module in turn, then write
the per-module score and the survivors to results/mutation.md.

Usage: python tools/mutation.py [--jobs N] [--report-only] [MODULE.py ...]   (default: every module in
[tool.mutmut] only_mutate of pyproject.toml). Survivors named (back-quoted) in the "Equivalent mutants" section of
docs/testing.md are left out of the score, and counted as such; "suspicious" mutants named in its "Suspicious
mutants" section (each checked by hand to fail a test) count as killed.
"""

from __future__ import annotations

import argparse
import datetime as dt
import platform
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

from svt_sim.machine import cpu_name

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
MUTMUT = [sys.executable, "-m", "mutmut"]
DETECTED = ("killed", "timeout")
EQUIV = re.compile(r"`([\w.ǁ]+__mutmut_\d+)`")


def modules_from_config() -> list[str]:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return list(tomllib.load(f)["tool"]["mutmut"]["only_mutate"])


def dotted(path: str) -> str:
    return path.removesuffix(".py").replace("/", ".")


def results() -> dict[str, str]:
    out = subprocess.run([*MUTMUT, "results", "--all", "true"], cwd=ROOT, capture_output=True, text=True, check=True)
    status = {}
    for line in out.stdout.splitlines():
        name, sep, st = line.strip().rpartition(": ")
        if sep and "__mutmut_" in name:
            status[name] = st
    return status


def _named_in(doc: str, section: str) -> set[str]:
    """The mutant names back-quoted in one `## section` of docs/testing.md (up to the next `## ` heading)."""
    return set(EQUIV.findall(doc.partition(f"\n## {section}")[2].partition("\n## ")[0]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("modules", nargs="*", help="source files, e.g. companion/core/safety.py")
    ap.add_argument("--jobs", type=int, default=2, help="mutants tested at once (default 2)")
    ap.add_argument("--report-only", action="store_true", help="do not run mutmut, report the last results")
    ap.add_argument("--out", default="results/mutation.md")
    a = ap.parse_args(argv)
    known = modules_from_config()
    mods = a.modules or known
    unknown = [m for m in mods if m not in known]
    if unknown:
        print(f"error: not a mutated module (see [tool.mutmut] only_mutate): {', '.join(unknown)}", file=sys.stderr)
        return 2
    times: dict[str, float] = {}
    if not a.report_only:
        for m in mods:
            t0 = dt.datetime.now()
            print(f"== mutmut: {m}", flush=True)
            rc = subprocess.run([*MUTMUT, "run", "--max-children", str(a.jobs), f"{dotted(m)}.*"], cwd=ROOT).returncode
            if rc != 0:
                print(f"error: mutmut run failed for {m} (exit {rc})", file=sys.stderr)
                return 1
            times[m] = (dt.datetime.now() - t0).total_seconds()
    doc = (ROOT / "docs/testing.md").read_text(encoding="utf-8")
    equivalent = _named_in(doc, "Equivalent mutants")
    # mutmut's "suspicious": its test runner raised instead of returning an exit code; those checked by hand to fail
    # a test under plain pytest are listed, and count as caught
    checked = _named_in(doc, "Suspicious mutants")
    status = results()
    rows, survivors = [], []
    for m in mods:
        mine = {k: v for k, v in status.items() if k.startswith(dotted(m) + ".")}
        mine = {k: ("killed" if v == "suspicious" and k in checked else v) for k, v in mine.items()}
        c = Counter(mine.values())
        eq = sum(1 for k, v in mine.items() if v not in (*DETECTED, "not checked") and k in equivalent)
        det = sum(c[s] for s in DETECTED)
        unchecked = c["not checked"]
        denom = len(mine) - eq - unchecked
        score = f"{100.0 * det / denom:.1f} %" if denom > 0 else "-"
        left = sorted(k for k, v in mine.items() if v not in DETECTED and v != "not checked" and k not in equivalent)
        survivors += [f"- `{k}`: {mine[k]}" for k in left]
        rows.append(
            f"| {m} | {len(mine)} | {c['killed']} | {c['timeout']} | {eq} | {len(left)} | {unchecked} | {score} |"
            + (f" {times[m] / 60:.0f} min |" if m in times else " - |")
        )
    head = (
        f"Mutation testing, {dt.date.today().isoformat()}, {cpu_name()} ({platform.machine()}), "
        f"mutmut with {a.jobs} processes: `make mutation`\n\n"
        "| module | mutants | killed | timeout | equivalent | survived | not run | score | time |\n"
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n"
    )
    text = head + "\n".join(rows) + "\n\nSurvivors not listed as equivalent in docs/testing.md:\n\n"
    text += ("\n".join(survivors) if survivors else "none") + "\n"
    out = ROOT / a.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(text)
    print(f"written to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
