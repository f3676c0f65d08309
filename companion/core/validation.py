"""Validated, frozen parameter models (pydantic) and the one-line messages for what fails their validation.

Every parameter class of the project is a frozen pydantic dataclass with `MODEL_CONFIG`; its limits sit on its fields
(`Field(gt=0, le=20)`), choices are enums, cross-field rules are validators that raise `FieldProblem` naming the
field at fault. `problems()` turns a pydantic `ValidationError` into one line per problem, each naming the key and
the value, e.g. ``tracker.offset_m: must be > 0 and <= 20, got -1``. The TOML config (companion/config.py) and the
MQTT commands (companion/commands.py) both report through it.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import json
import types
import typing
from collections.abc import Hashable, Iterable, Sequence
from typing import Annotated, Any, TypeVar

import annotated_types as at
import typing_extensions
from pydantic import ConfigDict, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import ErrorDetails

__all__ = [
    "MODEL_CONFIG",
    "FieldProblem",
    "Matches",
    "got",
    "one_line",
    "problems",
    "show",
    "type_name",
    "validate_document",
]

# Unknown keys are errors, NaN and infinities are not numbers.
MODEL_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class Matches:
    """What a string field's `pattern` means, in words, for the error message: ``Annotated[str, Field(pattern=...),
    Matches("1-64 letters, digits, '_', '.', '-'")]``."""

    doc: str


class FieldProblem(ValueError):
    """A cross-field rule broken: `items` are (key, message) pairs, the key relative to the model that raised it.
    In a message, ``{here}`` stands for the model's own dotted path (e.g. ``safety.geofence``)."""

    def __init__(self, items: Sequence[tuple[str, str]]) -> None:
        self.items = tuple(items)
        super().__init__("; ".join(f"{k}: {m}" for k, m in self.items))


def validate_document(typ: type[T], doc: object) -> T:
    """`doc` (a parsed TOML or JSON document) as a `typ`, validated strictly as JSON: a number is not a string, a
    boolean is not a number, an array may stand for a tuple. Raises pydantic's ValidationError."""
    # NaN and infinities pass through json as NaN / Infinity, so they are reported as non-finite, not as bad JSON.
    text = json.dumps(doc, allow_nan=True, default=str)
    result: T = _adapter(typing.cast(Hashable, typ)).validate_json(text, strict=True)
    return result


@functools.cache  # building an adapter compiles the type's validator
def _adapter(typ: Hashable) -> TypeAdapter[Any]:
    return TypeAdapter(typing.cast(Any, typ))


# --- messages ------------------------------------------------------------------------------------------------------


def show(v: object) -> str:
    """A value as a message shows it: integral floats without '.0', strings quoted, booleans as TOML/JSON spell them."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    if isinstance(v, str):
        return repr(v)
    return str(v)


def type_name(v: object, table: str = "table") -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, (int, float)):
        return "number"
    if isinstance(v, str):
        return "string"
    if isinstance(v, list):
        return "array"
    if isinstance(v, dict):
        return table
    return type(v).__name__


def got(v: object, table: str = "table") -> str:
    """What a message says it got: 'number 3', 'string "x"', 'array'."""
    return type_name(v, table) if isinstance(v, (dict, list)) or v is None else f"{type_name(v, table)} {show(v)}"


def _unwrap(tp: Any) -> tuple[Any, list[Any], bool]:
    """(the bare type, its Annotated metadata, whether None is allowed) of an annotation."""
    meta: list[Any] = []
    optional = False
    while True:
        if typing.get_origin(tp) is Annotated:
            base, *extras = typing.get_args(tp)
            for x in extras:
                meta.extend(x.metadata if isinstance(x, FieldInfo) else [x])
            tp = base
            continue
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            optional = optional or len(args) < len(typing.get_args(tp))
            if len(args) == 1:
                tp = args[0]
                continue
        return tp, meta, optional


def _fields(tp: Any) -> dict[str, tuple[Any, list[Any]]]:
    """name -> (annotation, metadata) of a pydantic dataclass, model or TypedDict; empty for anything else."""
    pf: dict[str, FieldInfo] | None = getattr(tp, "__pydantic_fields__", None) or getattr(tp, "model_fields", None)
    if pf:
        return {k: (f.annotation, list(f.metadata)) for k, f in pf.items()}
    if typing_extensions.is_typeddict(tp):
        return {k: (a, []) for k, a in typing.get_type_hints(tp, include_extras=True).items()}
    return {}


def _at(root: Any, loc: Sequence[str | int]) -> tuple[Any, list[Any], bool]:
    """The (bare type, metadata, optional) of the field at `loc` below `root`; (None, [], False) if not found."""
    tp, meta, optional = _unwrap(root)
    for part in loc:
        if isinstance(part, int):
            args = typing.get_args(tp)
            if not args:
                return None, [], False
            item = args[0] if len(args) == 2 and args[1] is Ellipsis else args[min(part, len(args) - 1)]
            tp, meta, optional = _unwrap(item)
            continue
        f = _fields(tp).get(part)
        if f is None:
            return None, [], False
        tp, meta, optional = _unwrap(f[0])
        meta = f[1] + meta
    return tp, meta, optional


def _range(meta: Iterable[Any], ctx: dict[str, Any]) -> str:
    """'> 0 and <= 20' from a field's bounds (else from the one bound the error reports)."""
    reported = [cls(ctx[k]) for k, cls in (("gt", at.Gt), ("ge", at.Ge), ("lt", at.Lt), ("le", at.Le)) if k in ctx]
    lo = hi = ""
    for m in [*meta, *reported]:
        if isinstance(m, at.Gt):
            lo = f"> {show(m.gt)}"
        elif isinstance(m, at.Ge):
            lo = f">= {show(m.ge)}"
        elif isinstance(m, at.Lt):
            hi = f"< {show(m.lt)}"
        elif isinstance(m, at.Le):
            hi = f"<= {show(m.le)}"
    return " and ".join(x for x in (lo, hi) if x)


def limits(root: Any, loc: Sequence[str]) -> str:
    """What a field accepts, in the words of its error messages (and of docs/configuration.md's range column):
    '> 0 and <= 20', 'svt | baseline', or its pattern's description; '' when anything of its type goes. For an
    array, what each item accepts."""
    bare, meta, _ = _at(root, loc)
    if typing.get_origin(bare) is tuple:
        bare, meta, _ = _at(root, [*loc, 0])
    if isinstance(bare, type) and issubclass(bare, enum.Enum):
        return " | ".join(str(m.value) for m in bare)
    doc = next((m.doc for m in meta if isinstance(m, Matches)), None)
    return doc if doc is not None else _range(meta, {})


def _dotted(parts: Iterable[str | int]) -> str:
    return ".".join(str(p) for p in parts)


def problems(
    error: ValidationError | Sequence[ErrorDetails],
    root: Any = None,
    *,
    base: Sequence[str] = (),
    table: str = "table",
    key: str = "key",
) -> list[str]:
    """One ``'dotted.key: what is wrong, got value'`` line per error of validating a `root`.

    `root` is the validated type (for the bounds and choices of a field; without it a message names only the bound
    that failed). `base` is prepended to every key; `table` and `key` are how the document's kind calls a nested
    mapping and its entries (TOML: table, key; JSON: object, field)."""
    out: list[str] = []
    errors = error.errors(include_url=False) if isinstance(error, ValidationError) else error
    for e in errors:
        loc = [*base, *e["loc"]]
        v = e.get("input")
        typ = e["type"]
        ctx = e.get("ctx") or {}
        # Tuple items are named by their index after the key: 'camera.mount_offset_body_m: [2]: ...'.
        names = [p for p in loc if isinstance(p, str)]
        idx = "".join(f"[{p}]: " for p in loc if isinstance(p, int))
        bare, meta, optional = _at(root, e["loc"])
        where = _dotted(names)
        if typ in ("unexpected_keyword_argument", "extra_forbidden"):
            parent_loc = e["loc"][:-1]
            parent = _dotted([*base, *parent_loc])
            known = ", ".join(_fields(_at(root, parent_loc)[0]))
            what = f"known {key}s of [{parent}]" if parent else "known"
            out.append(f"{where}: unknown {key} ({what}: {known})")
        elif typ == "value_error" and isinstance(ctx.get("error"), FieldProblem):
            for k, msg in ctx["error"].items:
                msg = msg.replace("{here}", where) if where else msg.replace("{here}.", "")
                out.append(f"{_dotted([*names, k])}: {msg}")
        elif typ == "value_error":
            out.append(f"{where}: {idx}{ctx.get('error', e['msg'])}")
        elif typ in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
            out.append(f"{where}: {idx}must be {_range(meta, ctx)}, got {show(v)}")
        elif typ == "finite_number":
            out.append(f"{where}: {idx}must be a finite number, got {v}")
        elif typ == "enum" and isinstance(bare, type) and issubclass(bare, str) and not isinstance(v, str):
            out.append(f"{where}: {idx}expected a string, got {got(v, table)}")
        elif typ == "enum" and isinstance(bare, type) and issubclass(bare, enum.Enum):
            out.append(f"{where}: {idx}must be one of {', '.join(str(m.value) for m in bare)}, got {show(v)}")
        elif typ == "string_pattern_mismatch":
            doc = next((m.doc for m in meta if isinstance(m, Matches)), f"a string matching {ctx.get('pattern')}")
            out.append(f"{where}: {idx}must be {doc}, got {show(v)}")
        elif typ in ("float_type", "float_parsing"):
            out.append(f"{where}: {idx}expected a number, got {got(v, table)}")
        elif typ in ("int_type", "int_parsing", "int_from_float"):
            out.append(f"{where}: {idx}expected an integer, got {got(v, table)}")
        elif typ in ("bool_type", "bool_parsing"):
            out.append(f"{where}: {idx}expected true or false, got {got(v, table)}")
        elif typ == "string_type":
            out.append(f"{where}: {idx}expected a string, got {got(v, table)}")
        elif typ in ("tuple_type", "list_type"):
            out.append(f"{where}: {idx}expected an array, got {got(v, table)}")
        elif typ == "too_long" or (typ == "missing" and idx):  # a fixed-length array of the wrong length
            arr_loc = e["loc"] if typ == "too_long" else e["loc"][:-1]
            n = len(typing.get_args(_at(root, arr_loc)[0]))
            n_got = len(v) if isinstance(v, list) else "other"
            out.append(f"{where}: expected an array of {n} numbers, got {n_got} values")
        elif typ in ("dataclass_type", "model_type", "dict_type", "model_attributes_type", "typed_dict_type"):
            alt = ' or "none"' if optional else ""
            what = f"a {table} [{where}]" if table == "table" else f"an {table}"
            out.append(f"{where}: expected {what}{alt}, got {got(v, table)}")
        elif typ == "missing":
            out.append(f"{where}: missing")
        else:  # a kind no field of ours produces today: pydantic's own words, still on one line
            out.append(f"{where}: {idx}{e['msg'].splitlines()[0]}, got {show(v)}")
    # A `too_long` and a `missing` of the same array say the same thing.
    return list(dict.fromkeys(out))


def one_line(exc: BaseException) -> str:
    """An exception as one line for a CLI: a ValidationError as its problems (`; `-joined), else its first line."""
    if isinstance(exc, ValidationError):
        return "; ".join(problems(exc))
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
