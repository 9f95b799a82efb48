"""Reading JSON documents field by field, each error naming the file and the field.

One set of helpers for every JSON document the project reads (scene models, scan sessions, room
specs): a value of the wrong type, a missing field, a number out of range or a path that would
leave its folder becomes one :class:`~quake_addon.errors.QuakeError` line such as
``session.json, field 'spots[2]': must be a string, got number``.
"""
from __future__ import annotations

import copy
import json
import math
import re

from .errors import QuakeError


def json_type(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)):
        return "array"
    if isinstance(value, dict):
        return "object"
    return type(value).__name__


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class Ctx:
    """Where parsing happens (the file) so every error can name it; ``error_type`` is the
    :class:`~quake_addon.errors.QuakeError` subclass raised (each document kind has its own)."""

    error_type = QuakeError

    def __init__(self, source, error_type=None):
        self.source = source
        if error_type is not None:
            self.error_type = error_type

    def error(self, fld: str, message: str) -> QuakeError:
        return self.error_type(message, path=self.source, field=fld or None)


def join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def as_dict(ctx: Ctx, value, fld: str) -> dict:
    if not isinstance(value, dict):
        raise ctx.error(fld, f"must be an object, got {json_type(value)}")
    for k in value:
        if not isinstance(k, str):
            raise ctx.error(fld, f"keys must be strings, got {k!r}")
    return value


def as_list(ctx: Ctx, value, fld: str) -> list:
    if not isinstance(value, (list, tuple)):
        raise ctx.error(fld, f"must be an array, got {json_type(value)}")
    return list(value)


class Fields:
    """Reads the keys of one JSON object and remembers which were known."""

    def __init__(self, ctx: Ctx, data, path: str, known: tuple[str, ...]):
        self.ctx = ctx
        self.path = path
        self.data = as_dict(ctx, data, path)
        self.known = known

    def f(self, key: str) -> str:
        return join(self.path, key)

    def has(self, key: str) -> bool:
        return key in self.data and self.data[key] is not None

    def get(self, key: str, required: bool = True, default=None):
        if key not in self.data or (self.data[key] is None and not required):
            if required:
                raise self.ctx.error(self.f(key), "missing required field")
            return default
        return self.data[key]

    def number(self, key: str, required: bool = True, default=None, *, gt=None, ge=None,
               le=None, unit: str = "") -> float | None:
        if not required and not self.has(key):
            return default
        return number(self.ctx, self.get(key), self.f(key), gt=gt, ge=ge, le=le, unit=unit)

    def string(self, key: str, required: bool = True, default=None) -> str | None:
        if not required and not self.has(key):
            return default
        value = self.get(key)
        if not isinstance(value, str):
            raise self.ctx.error(self.f(key), f"must be a string, got {json_type(value)}")
        if not value.strip():
            raise self.ctx.error(self.f(key), "must not be empty")
        return value

    def extras(self) -> dict:
        out = {}
        for k, v in self.data.items():
            if k in self.known:
                continue
            try:  # extras are written back as JSON: they must stay JSON
                json.dumps(v, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise self.ctx.error(self.f(k), f"extra field is not plain JSON data ({exc})") from None
            out[k] = copy.deepcopy(v)
        return out


def number(ctx: Ctx, value, fld: str, *, gt=None, ge=None, le=None, unit: str = "") -> float:
    if not is_number(value):
        raise ctx.error(fld, f"must be a number, got {json_type(value)}")
    x = float(value)
    if not math.isfinite(x):
        raise ctx.error(fld, f"must be a finite number, got {x}")
    u = f" {unit}" if unit else ""
    if gt is not None and not x > gt:
        raise ctx.error(fld, f"must be > {gt:g}{u}, got {x:g}")
    if ge is not None and not x >= ge:
        raise ctx.error(fld, f"must be >= {ge:g}{u}, got {x:g}")
    if le is not None and not x <= le:
        raise ctx.error(fld, f"must be <= {le:g}{u}, got {x:g}")
    return x


def vector(ctx: Ctx, value, fld: str, n: int, what: str | None = None) -> tuple[float, ...]:
    what = what or {2: "[x, y]", 3: "[x, y, z]"}.get(n, "")
    if not isinstance(value, (list, tuple)) or len(value) != n:
        got = f"{len(value)} values" if isinstance(value, (list, tuple)) else json_type(value)
        raise ctx.error(fld, f"must be an array of {n} numbers {what}, got {got}")
    out = []
    for k, x in enumerate(value):
        if not is_number(x):
            raise ctx.error(fld, f"component {k} must be a number, got {json_type(x)}")
        if not math.isfinite(float(x)):
            raise ctx.error(fld, f"component {k} must be a finite number, got {float(x)}")
        out.append(float(x))
    return tuple(out)


def relpath_problem(relpath: str, folder: str = "scene folder") -> str | None:
    """Why ``relpath`` is not an acceptable in-folder path, or None if it is.

    Only the spelling is checked here (no file system): empty, absolute
    (``/x``, ``C:\\x``, ``\\\\server``), backslash separators, ``.`` / ``..``
    components, or an empty component (``a//b``).  ``folder`` names the folder in messages.
    """
    if not isinstance(relpath, str):
        return f"must be a path string, got {json_type(relpath)}"
    if not relpath:
        return "path must not be empty"
    if relpath.startswith(("/", "\\")) or re.match(r"[A-Za-z]:", relpath):
        return (f"absolute path {relpath!r} is not allowed: paths are relative to the "
                f"{folder} and must stay inside it")
    if "\\" in relpath:
        return f"path {relpath!r} uses '\\'; write '/' as the separator"
    parts = relpath.split("/")
    if ".." in parts:
        return f"path {relpath!r} contains '..': paths must stay inside the {folder}"
    if any(p in ("", ".") for p in parts):
        return f"path {relpath!r} has an empty or '.' component; write it plainly (a/b.ply)"
    return None


#: Deepest nesting any of our documents needs is about 6 (a room spec's furniture parameters); 64
#: leaves room for users' extras and stops a hostile file before Python's recursion limit does.
MAX_DEPTH = 64


def check_depth(data, source=None, error_type=QuakeError, limit: int = MAX_DEPTH) -> None:
    """Refuse a document nested deeper than ``limit`` (checked without recursion)."""
    stack = [(data, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, dict):
            children = value.values()
        elif isinstance(value, (list, tuple)):
            children = value
        else:
            continue
        if depth > limit:
            raise error_type(f"nested deeper than {limit} levels: not a document this program writes", source)
        stack.extend((c, depth + 1) for c in children)


def loads(text: str, source=None, error_type=QuakeError, *, object_pairs_hook=None, limit: int = MAX_DEPTH):
    """``json.loads`` with one clear error for bad JSON and for nesting beyond ``limit``."""
    try:
        data = json.loads(text, object_pairs_hook=object_pairs_hook)
    except json.JSONDecodeError as exc:
        raise error_type(f"invalid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})", source,
                         line=exc.lineno) from None
    except RecursionError:
        raise error_type(f"nested deeper than {limit} levels: not a document this program writes", source) from None
    check_depth(data, source, error_type, limit)
    return data
