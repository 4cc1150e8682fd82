"""One checker for the inputs users write: recipes, profiles, experiment specs, placement and
camera-shift files, trial records, a MoGe-2 checkpoint's model_config. A schema is a frozen
dataclass marked `@schema` whose field types say what is allowed (`Literal` choices, `Annotated`
ranges such as `Positive`); `parse` turns JSON data into it (or into any type, such as one
command-line value) with pydantic, strictly (no "3" for 3, no 2.5 for an int, no NaN), or raises
G3VLAError with one line that names the first bad field and what it allows. Unknown keys are errors,
listed with the known ones, so a typo never falls back to a default.

A field the file writes in another form than the schema holds converts on the way in: a string in a
form (`written_as`, e.g. "libero_object:0" as a task's (suite, id)), a count standing for its
indices (`Indices`), or any `BeforeValidator` whose ValueError says what is wrong and which may
parse a part with `validated`; its errors name the field as the schema's own do.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Annotated, Any, TypeVar

import pydantic
from pydantic import AfterValidator, BeforeValidator, ConfigDict, Field, TypeAdapter, ValidationError
from pydantic_core import PydanticCustomError

from cache_schemas.errors import G3VLAError

T = TypeVar("T")

Positive = Annotated[int, Field(ge=1)]
NonNegative = Annotated[int, Field(ge=0)]
PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, lt=1)]  # Adam's betas
NonEmpty = Annotated[str, Field(min_length=1)]
NonEmptyPath = Annotated[NonEmpty, AfterValidator(lambda text: Path(text))]

SCHEMA_CONFIG = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


def _count_as_indices(value: Any) -> Any:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise ValueError("a count must be at least 1")
        return tuple(range(value))
    # What a converter returns is checked as Python data, where only a tuple is a tuple.
    return tuple(value) if isinstance(value, list) else value


# A list of indices, or a count N standing for 0..N-1 (e.g. "seeds": 3).
Indices = Annotated[tuple[NonNegative, ...], BeforeValidator(_count_as_indices)]


def written_as(convert: Callable[[str], Any]) -> BeforeValidator:
    """A field the file writes as a string and the schema holds as `convert(string)`; `convert`
    raises ValueError saying what form the string must take."""

    def from_text(value: Any) -> Any:
        if not isinstance(value, str):
            raise ValueError("expected a string")
        return convert(value)

    return BeforeValidator(from_text)


def schema(cls: type[T]) -> type[T]:
    """Marks a dataclass as a schema: unknown keys and loose types are errors when it is parsed."""
    return pydantic.with_config(SCHEMA_CONFIG)(cls)


@functools.cache
def _adapter(cls: Any) -> TypeAdapter:
    # A schema carries its own config; a bare type (one command-line value) gets the same one.
    return TypeAdapter(cls) if dataclasses.is_dataclass(cls) else TypeAdapter(cls, config=SCHEMA_CONFIG)


def parse(cls: type[T], data: Any, where: str, given: Mapping[str, Any] | None = None) -> T:
    """`data` (as read from JSON) as a `cls`, or G3VLAError naming `where`, the field and the problem.
    `given` holds fields the program fills in (a spec's folder), never the data's to set."""
    given = dict(given or {})
    if given and isinstance(data, dict):
        if taken := sorted(set(data) & set(given)):
            raise G3VLAError(_unknown_key(where, (), taken[0], _known_keys(cls, (), hidden=given)))
        data = {**data, **given}
    try:
        text = json.dumps(data)  # NaN and Infinity pass here, and are refused by field below
    except (TypeError, ValueError) as exc:
        raise G3VLAError(f"{where}: not JSON data ({exc})") from None
    try:
        return _adapter(cls).validate_json(text)
    except ValidationError as exc:
        raise G3VLAError(describe(exc.errors()[0], cls, where, hidden=given)) from None


def validated(cls: type[T], data: Any) -> T:
    """`data` as a `cls`, as strictly as `parse` reads it, for a converter inside a schema: its
    errors, raised as pydantic's, are reported under the converter's field, unknown keys listed
    with `cls`'s known ones."""
    try:
        return _adapter(cls).validate_json(json.dumps(data))
    except ValidationError as exc:
        errors = [
            {"type": PydanticCustomError(e["type"], e["msg"], _context(e, cls)), "loc": e["loc"], "input": e.get("input")}
            for e in exc.errors()
        ]
        raise ValidationError.from_exception_data(exc.title, errors) from None


def _context(error: dict[str, Any], cls: type) -> dict[str, Any] | None:
    if error["type"] != "unexpected_keyword_argument":
        return None
    return {"known": _known_keys(cls, tuple(error["loc"])[:-1])}


def describe(error: dict[str, Any], cls: Any, where: str, hidden: Mapping[str, Any] | None = None) -> str:
    """One pydantic error as the user's line: `where: field.sub[i]: problem (got value)`."""
    loc = tuple(error["loc"])
    path = _path(where, loc)
    if error["type"] == "unexpected_keyword_argument":
        known = (error.get("ctx") or {}).get("known") or _known_keys(cls, loc[:-1], hidden=hidden if len(loc) == 1 else None)
        return _unknown_key(where, loc[:-1], loc[-1], known)
    if error["type"] in ("missing", "missing_argument"):
        return f"{path}: missing"
    message = error["msg"].removeprefix("Value error, ")  # a converter's ValueError: its own words
    message = message[0].lower() + message[1:]
    return f"{path}: {message} (got {_shown(error.get('input'))})"


def _unknown_key(where: str, loc: tuple, key: Any, known: list[str]) -> str:
    return f"{_path(where, loc)}: unknown key '{key}'" + (f" (known: {', '.join(known)})" if known else "")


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


def _known_keys(cls: Any, loc: tuple, hidden: Mapping[str, Any] | None = None) -> list[str]:
    """The field names of the dataclass reached from `cls` along `loc` (list indices skipped), but
    the `hidden` ones (given by the program)."""
    current: Any = cls
    for part in loc:
        if isinstance(part, int):
            continue
        current = _dataclass_in(typing.get_type_hints(current).get(part))
        if current is None:
            return []
    return [f.name for f in dataclasses.fields(current) if f.name not in (hidden or {})] if dataclasses.is_dataclass(current) else []


def _dataclass_in(hint: Any) -> type | None:
    """The dataclass a field's type holds: itself, or inside Optional / tuple[X, ...] / Annotated."""
    if dataclasses.is_dataclass(hint):
        return hint
    for arg in typing.get_args(hint):
        found = _dataclass_in(arg)
        if found is not None:
            return found
    return None
