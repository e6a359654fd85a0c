"""The machinery under the configuration records of :mod:`uavq_cli.config`: validating a record with
pydantic, dumping and copying it, building one from a trusted file without validating it again, and
saying a validation error in one line.

The records are stdlib dataclasses that pydantic validates (each field's ``Field`` bounds and description,
each record's ``__post_init__`` checks): importing pydantic's validation machinery costs about as much as
the rest of ``uavq status`` together, so it is imported only when something is validated or dumped
(:func:`validator`); :func:`construct` needs none of it.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from typing import TYPE_CHECKING, Optional

if TYPE_CHECKING:
    from pydantic import ValidationError


class Section:
    """What every configuration record offers: validation into it, a dump and a copy (the calls of the
    pydantic model API uavq uses). Plain construction, ``GridConfig(width=3)``, runs the record's own
    checks (``__post_init__``) but not the fields' bounds: input from outside goes through
    :meth:`model_validate`."""

    __slots__ = ()
    # how pydantic validates every record: unknown keys and NaN/±inf refused; an aliased field (its name in
    # config.json differs from its Python name) accepted under either
    __pydantic_config__ = {"extra": "forbid", "allow_inf_nan": False, "validate_by_name": True,
                           "validate_by_alias": True}

    @classmethod
    def model_validate(cls, data):
        """``data`` (a dict, or a record) validated into this record; pydantic.ValidationError if it is not one."""
        from pydantic import ValidationError

        try:
            return validator(cls).validate_python(data)
        except ValidationError as exc:
            raise _as_model_errors(exc, cls.__name__) from None

    def model_dump(self, mode: str = "python") -> dict:
        """The record as a dict keyed as in config.json; ``mode="json"``: JSON types (lists for tuples)."""
        return self._trim(validator(type(self)).dump_python(self, mode=mode, by_alias=True))

    def _trim(self, data: dict) -> dict:
        """Drop from a dump the keys a record leaves out of config.json when unset (none by default)."""
        return data

    def model_copy(self, update: Optional[dict] = None):
        """A copy with the fields in ``update`` (by Python name) replaced; the record's checks run again."""
        return dataclasses.replace(self, **(update or {}))


_VALIDATORS: dict = {}


def validator(cls):
    """pydantic's TypeAdapter for the record class ``cls``, built on first use."""
    adapter = _VALIDATORS.get(cls)
    if adapter is None:
        from pydantic import Field, TypeAdapter

        # the field annotations are strings naming Field, resolved now in the records' own module
        vars(sys.modules[cls.__module__])["Field"] = Field
        adapter = _VALIDATORS[cls] = TypeAdapter(cls)
    return adapter


# pydantic words a dataclass's errors as for a call; say them as for a model, as config errors always read
_MODEL_ERROR = {"unexpected_keyword_argument": "extra_forbidden", "missing_argument": "missing",
                "dataclass_type": "model_type"}


def _as_model_errors(exc: "ValidationError", title: str) -> "ValidationError":
    from pydantic import ValidationError

    errors = []
    for e in exc.errors():
        kind = _MODEL_ERROR.get(e["type"], e["type"])
        ctx = e.get("ctx")
        if kind == "model_type":
            ctx = {"class_name": (ctx or {}).get("class_name", title)}
        errors.append({"type": kind, "loc": e["loc"], "input": e.get("input"), **({"ctx": ctx} if ctx else {})})
    return ValidationError.from_exception_data(title, errors)


def first_error(exc: "ValidationError") -> str:
    """One readable line from a pydantic ValidationError."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("__root__",))
    msg = err.get("msg", "invalid value")
    msg = msg.removeprefix("Value error, ")
    return f"{loc}: {msg}" if loc else msg


def construct(cls, data: dict):
    """A ``cls`` record from ``data`` (keyed as in config.json) with no validation and no ``__post_init__``."""
    record = object.__new__(cls)
    known = set()
    for f in dataclasses.fields(cls):
        alias = re.search(r"alias=['\"](\w+)", f.type)  # the Field in the field's annotation names it
        key = alias.group(1) if alias and alias.group(1) in data else f.name
        known.add(key)
        if key in data:
            value = data[key]
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            raise KeyError(f.name)
        object.__setattr__(record, f.name, _tuples(value))
    if set(data) - known:
        raise KeyError(sorted(set(data) - known)[0])
    return record


def _tuples(value):
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value
