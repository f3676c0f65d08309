"""JSON schemas of the MQTT payloads (status, event, cmd, ack; documented in docs/mqtt.md) and a small validator.

`validate` covers the subset of JSON Schema these files use (type, properties, required, additionalProperties,
items, minItems, maxItems, enum, minimum, maximum, minLength, maxLength, pattern), so that tests and ground tools
need no extra dependency. If `jsonschema` is installed, `validate_strict` also runs it.
"""

from __future__ import annotations

import json
import math
import re
from functools import cache
from importlib import resources
from typing import Any

__all__ = ["SCHEMA_NAMES", "load_schema", "validate", "validate_strict"]

SCHEMA_NAMES = ("status", "event", "cmd", "ack")


@cache
def load_schema(name: str) -> dict[str, Any]:
    if name not in SCHEMA_NAMES:
        raise KeyError(f"no schema {name!r} (one of {', '.join(SCHEMA_NAMES)})")
    text = resources.files(__name__).joinpath(f"{name}.json").read_text(encoding="utf-8")
    doc: dict[str, Any] = json.loads(text)
    return doc


def _is_type(v: object, t: str) -> bool:
    if t == "null":
        return v is None
    if t == "boolean":
        return isinstance(v, bool)
    if t == "integer":
        return isinstance(v, int) and not isinstance(v, bool)
    if t == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if t == "string":
        return isinstance(v, str)
    if t == "array":
        return isinstance(v, list)
    if t == "object":
        return isinstance(v, dict)
    raise ValueError(f"schema: unsupported type {t!r}")


def validate(instance: object, schema: dict[str, Any], path: str = "$") -> list[str]:
    """Every violation of `schema` by `instance`, as 'path: problem' lines; empty when valid."""
    errors: list[str] = []
    t = schema.get("type")
    if t is not None:
        ts = [t] if isinstance(t, str) else list(t)
        if not any(_is_type(instance, x) for x in ts):
            return [f"{path}: expected {' or '.join(ts)}, got {json.dumps(instance)[:60]}"]
    if "enum" in schema and instance not in schema["enum"]:
        errors.append(f"{path}: {json.dumps(instance)[:60]} not one of {schema['enum']}")
    if isinstance(instance, (int, float)) and not isinstance(instance, bool):
        if "minimum" in schema and instance < schema["minimum"]:
            errors.append(f"{path}: {instance} < minimum {schema['minimum']}")
        if "maximum" in schema and instance > schema["maximum"]:
            errors.append(f"{path}: {instance} > maximum {schema['maximum']}")
    if isinstance(instance, str):
        if "minLength" in schema and len(instance) < schema["minLength"]:
            errors.append(f"{path}: shorter than {schema['minLength']}")
        if "maxLength" in schema and len(instance) > schema["maxLength"]:
            errors.append(f"{path}: longer than {schema['maxLength']}")
        if "pattern" in schema and not re.search(schema["pattern"], instance):
            errors.append(f"{path}: does not match {schema['pattern']}")
    if isinstance(instance, list):
        if "minItems" in schema and len(instance) < schema["minItems"]:
            errors.append(f"{path}: fewer than {schema['minItems']} items")
        if "maxItems" in schema and len(instance) > schema["maxItems"]:
            errors.append(f"{path}: more than {schema['maxItems']} items")
        if "items" in schema:
            for i, item in enumerate(instance):
                errors.extend(validate(item, schema["items"], f"{path}[{i}]"))
    if isinstance(instance, dict):
        props: dict[str, Any] = schema.get("properties", {})
        for key in schema.get("required", []):
            if key not in instance:
                errors.append(f"{path}: missing required {key!r}")
        extra = schema.get("additionalProperties", True)
        for key, value in instance.items():
            if key in props:
                errors.extend(validate(value, props[key], f"{path}.{key}"))
            elif extra is False:
                errors.append(f"{path}: unexpected property {key!r}")
            elif isinstance(extra, dict):
                errors.extend(validate(value, extra, f"{path}.{key}"))
    return errors


def validate_strict(instance: object, name: str) -> list[str]:
    """`validate` against the named schema, plus jsonschema's verdict when that package is installed."""
    schema = load_schema(name)
    errors = validate(instance, schema)
    try:
        import jsonschema  # optional
    except ImportError:
        return errors
    validator = jsonschema.Draft202012Validator(schema)
    errors.extend(f"jsonschema: {e.message}" for e in validator.iter_errors(instance))
    return errors
