"""Named, documented, validated algorithm parameters.

Every threshold of every stage is a field of a frozen dataclass declared with :func:`param`, which
records its default, a one-line doc and its valid range. The ``params`` JSON of a request is flat:
:func:`parse_params` spreads one dict over several stage dataclasses, refuses unknown keys and
out-of-range values with a :class:`~pipeline.errors.ParameterError`, and :func:`effective_params`
gives back what was really used (the response's ``params``).

Example
-------
>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class P:
...     sigma: float = param(1.0, "Gaussian sigma in px", gt=0)
>>> parse_params([P], {"sigma": 2})[0].sigma
2.0
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from .errors import ParameterError

__all__ = ["param", "parse_params", "effective_params", "describe_params"]


def param(
    default: Any,
    doc: str,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: Sequence[Any] | None = None,
    kind: type | None = None,
) -> Any:
    """Declare a documented parameter field of a frozen dataclass.

    Parameters
    ----------
    default : bool, int, float, str or None
        Default value; its type is the field's type (an int default accepts only ints,
        a float default accepts ints and floats).
    doc : str
        What the parameter controls, with its unit.
    ge, gt, le, lt : float, optional
        Inclusive / exclusive bounds.
    choices : sequence, optional
        Allowed values (for strings).
    kind : type, optional
        With a ``None`` default: the type a given value must have (``float``: a number within
        the bounds, or ``null``); without it a ``None`` default accepts any JSON value.
    """
    meta = {"doc": doc, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices,
            "kind": kind}
    return dataclasses.field(default=default, metadata=meta)


def _coerce(name: str, value: Any, default: Any, meta: Mapping[str, Any]) -> Any:
    if default is None or meta.get("nullable"):
        if value is None:
            return None
    if default is None and meta.get("kind") is not None:
        default = meta["kind"]()  # the type's zero stands in for its checks below
    kind = type(default)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ParameterError(f"params.{name} must be a boolean, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
            isinstance(value, float) and not value.is_integer()
        ):
            raise ParameterError(f"params.{name} must be an integer, got {value!r}")
        value = int(value)
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"params.{name} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(f"params.{name} must be finite, got {value!r}")
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ParameterError(f"params.{name} must be a string, got {value!r}")
    elif default is not None and not isinstance(value, kind):
        raise ParameterError(f"params.{name} must be of type {kind.__name__}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ParameterError(f"params.{name} must be one of {list(choices)}, got {value!r}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        for key, ok, word in (
            ("ge", lambda v, b: v >= b, ">="),
            ("gt", lambda v, b: v > b, ">"),
            ("le", lambda v, b: v <= b, "<="),
            ("lt", lambda v, b: v < b, "<"),
        ):
            bound = meta.get(key)
            if bound is not None and not ok(value, bound):
                raise ParameterError(f"params.{name} must be {word} {bound}, got {value!r}")
    return value


def parse_params(classes: Iterable[type], data: Mapping[str, Any] | None) -> list[Any]:
    """Build one instance of each parameter dataclass from a flat mapping.

    Parameters
    ----------
    classes : iterable of dataclass types
        The stage parameter classes; their field names must not collide.
    data : mapping or None
        The client's ``params`` object.

    Returns
    -------
    list
        One instance per class, in order.

    Raises
    ------
    ParameterError
        On an unknown key, a wrong type or an out-of-range value.
    """
    classes = list(classes)
    data = dict(data or {})
    if not isinstance(data, dict):
        raise ParameterError("params must be a JSON object")
    known: dict[str, tuple[int, dataclasses.Field]] = {}
    for i, cls in enumerate(classes):
        for f in dataclasses.fields(cls):
            if f.name in known:
                raise RuntimeError(f"parameter {f.name!r} declared twice")  # programming error
            known[f.name] = (i, f)
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ParameterError(
            f"unknown parameter(s) {unknown}; known parameters are {sorted(known)}"
        )
    kwargs: list[dict[str, Any]] = [{} for _ in classes]
    for name, value in data.items():
        i, f = known[name]
        kwargs[i][name] = _coerce(name, value, f.default, f.metadata)
    out = []
    for cls, kw in zip(classes, kwargs):
        inst = cls(**kw)
        check = getattr(inst, "validate", None)
        if check is not None:
            check()  # cross-field rules raise ParameterError
        out.append(inst)
    return out


def effective_params(instances: Iterable[Any]) -> dict[str, Any]:
    """The flat dict of every parameter actually used."""
    out: dict[str, Any] = {}
    for inst in instances:
        out.update(dataclasses.asdict(inst))
    return out


def describe_params(classes: Iterable[type]) -> dict[str, dict[str, Any]]:
    """Name -> ``{"default", "doc", bounds...}`` for documentation and OpenAPI."""
    out: dict[str, dict[str, Any]] = {}
    for cls in classes:
        for f in dataclasses.fields(cls):
            entry = {"default": f.default, "doc": f.metadata.get("doc", "")}
            for key in ("ge", "gt", "le", "lt", "choices", "kind"):
                if f.metadata.get(key) is not None:
                    entry[key] = f.metadata[key]
            entry["stage"] = cls.__name__
            out[f.name] = entry
    return out
