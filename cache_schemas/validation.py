"""One checker for the inputs users write: recipes, profiles, specs. A schema is a frozen dataclass
marked `@schema` whose field types say what is allowed (`Literal` choices, `Annotated` ranges such
as `Positive`); `parse` turns JSON data into it with pydantic, strictly (no "3" for 3, no 2.5 for an
int, no NaN), or raises G3VLAError with one line that names the first bad field and what it allows.
Unknown keys are errors, listed with the known ones, so a typo never falls back to a default.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import typing
from typing import Annotated, Any, TypeVar

import pydantic
from pydantic import ConfigDict, Field, TypeAdapter, ValidationError

from cache_schemas.errors import G3VLAError

T = TypeVar("T")

Positive = Annotated[int, Field(ge=1)]
NonNegative = Annotated[int, Field(ge=0)]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, lt=1)]  # Adam's betas

SCHEMA_CONFIG = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


def schema(cls: type[T]) -> type[T]:
    """Marks a dataclass as a schema: unknown keys and loose types are errors when it is parsed."""
    return pydantic.with_config(SCHEMA_CONFIG)(cls)


@functools.cache
def _adapter(cls: type) -> TypeAdapter:
    return TypeAdapter(cls)


def parse(cls: type[T], data: Any, where: str) -> T:
    """`data` (as read from JSON) as a `cls`, or G3VLAError naming `where`, the field and the problem."""
    try:
        text = json.dumps(data)  # NaN and Infinity pass here, and are refused by field below
    except (TypeError, ValueError) as exc:
        raise G3VLAError(f"{where}: not JSON data ({exc})") from None
    try:
        return _adapter(cls).validate_json(text)
    except ValidationError as exc:
        raise G3VLAError(describe(exc.errors()[0], cls, where)) from None


def describe(error: dict[str, Any], cls: type, where: str) -> str:
    """One pydantic error as the user's line: `where: field.sub[i]: problem (got value)`."""
    loc = tuple(error["loc"])
    path = _path(where, loc)
    if error["type"] == "unexpected_keyword_argument":
        known = _known_keys(cls, loc[:-1])
        return f"{_path(where, loc[:-1])}: unknown key '{loc[-1]}'" + (f" (known: {', '.join(known)})" if known else "")
    if error["type"] in ("missing", "missing_argument"):
        return f"{path}: missing"
    message = error["msg"][0].lower() + error["msg"][1:]
    return f"{path}: {message} (got {_shown(error.get('input'))})"


def _path(where: str, loc: tuple) -> str:
    """`where: stages[0].train`, or `where` alone for the top level."""
    field_path = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc).lstrip(".")
    return f"{where}: {field_path}" if field_path else where


def _shown(value: Any) -> str:
    """A bad value as the error line shows it: itself when short, else its type."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    text = json.dumps(value) if isinstance(value, (int, float, str, bool, type(None), list, dict)) else ""
    return text if text and len(text) <= 80 else type(value).__name__


def _known_keys(cls: type, loc: tuple) -> list[str]:
    """The field names of the dataclass reached from `cls` along `loc` (list indices skipped)."""
    current: Any = cls
    for part in loc:
        if isinstance(part, int):
            continue
        current = _dataclass_in(typing.get_type_hints(current).get(part))
        if current is None:
            return []
    return [f.name for f in dataclasses.fields(current)] if dataclasses.is_dataclass(current) else []


def _dataclass_in(hint: Any) -> type | None:
    """The dataclass a field's type holds: itself, or inside Optional / tuple[X, ...] / Annotated."""
    if dataclasses.is_dataclass(hint):
        return hint
    for arg in typing.get_args(hint):
        found = _dataclass_in(arg)
        if found is not None:
            return found
    return None
