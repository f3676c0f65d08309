"""Output paths of the command-line tools, checked before any work is done: a bad one is a one-line error naming the
flag, and no output may overwrite an input or another output (a flight log overwritten by its own plot is lost)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path

__all__ = ["IMAGE_OUTPUTS", "folder_problem", "output_path_problems"]

IMAGE_OUTPUTS = (".png", ".jpg", ".jpeg")  # what the tools write still images as


def folder_problem(folder: Path, *, make: bool = True) -> str | None:
    """Try a file in the folder (made first, with its parents, if `make`): None if that works, else the OS's reason.
    Tried, since permissions alone say nothing to root, nor of /proc."""
    try:
        if make:
            folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return None
    except OSError as e:
        return str(e.strerror or e)
    except ValueError as e:  # a name the OS cannot take (a NUL in it)
        return str(e)


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def output_path_problems(
    inputs: Iterable[str | Path | None],
    outputs: Mapping[str, str | Path | None],
    suffixes: Mapping[str, tuple[str, ...]] | None = None,
) -> list[str]:
    """One line per problem: `outputs` maps a flag (e.g. "--plot") to its path (None: not asked for). A path must
    not be a folder, its folder must exist or be creatable, and it must differ from every input and other output;
    `suffixes` limits a flag's file types (e.g. {"--still": (".png", ".jpg")}). With no problem, the folders that
    are missing are made: no writer (CSV, MCAP, video, image) then fails after the work for want of one."""
    ins = [Path(p) for p in inputs if p is not None and "\0" not in str(p)]  # such an input was never read
    problems: list[str] = []
    seen: dict[Path, str] = {}
    for flag, raw in outputs.items():
        if raw is None:
            continue
        p = Path(raw)
        if "\0" in str(p):  # the OS takes no such name (ValueError, not OSError, from every call below)
            problems.append(f"{flag} {str(p)!r}: a path cannot hold a NUL character")
            continue
        allowed = (suffixes or {}).get(flag)
        if allowed and p.suffix.lower() not in allowed:
            problems.append(f"{flag} {p}: must end in {' or '.join(allowed)}")
            continue
        if p.is_dir():
            problems.append(f"{flag} {p}: is a folder")
            continue
        parent = p.parent
        existing = next((a for a in (parent, *parent.parents) if a.exists()), None)
        if existing is None or not existing.is_dir() or folder_problem(existing, make=False):
            problems.append(f"{flag} {p}: cannot write into {existing or parent}")
            continue
        if any(_same(p, i) or p.resolve() == i.resolve() for i in ins):
            problems.append(f"{flag} {p}: would overwrite an input")
            continue
        key = p.resolve()
        if key in seen:
            problems.append(f"{flag} {p}: is also {seen[key]}'s output")
            continue
        seen[key] = flag
    if not problems:
        for flag, raw in outputs.items():
            if raw is not None and (why := folder_problem(Path(raw).parent)):
                problems.append(f"{flag} {raw}: cannot make its folder: {why}")
    return problems
