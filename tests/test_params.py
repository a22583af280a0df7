from dataclasses import dataclass

import pytest

from pipeline.errors import ParameterError
from pipeline.params import describe_params, effective_params, param, parse_params


@dataclass(frozen=True)
class A:
    sigma: float = param(1.0, "sigma", gt=0)
    count: int = param(3, "count", ge=1, le=10)
    mode: str = param("x", "mode", choices=("x", "y"))
    flag: bool = param(True, "flag")


@dataclass(frozen=True)
class B:
    other: float = param(0.5, "other", ge=0, le=1)


def test_defaults_and_overrides():
    a, b = parse_params([A, B], {"sigma": 2, "other": 1})
    assert a.sigma == 2.0 and isinstance(a.sigma, float) and b.other == 1.0
    assert effective_params([a, b]) == {"sigma": 2.0, "count": 3, "mode": "x", "flag": True, "other": 1.0}


@pytest.mark.parametrize("data", [
    {"nope": 1}, {"sigma": 0}, {"sigma": "big"}, {"count": 2.5}, {"count": 11}, {"mode": "z"},
    {"flag": 1}, {"sigma": float("nan")}, {"count": True},
])
def test_invalid(data):
    with pytest.raises(ParameterError):
        parse_params([A, B], data)


def test_describe():
    d = describe_params([A])
    assert d["sigma"]["default"] == 1.0 and d["sigma"]["gt"] == 0 and d["mode"]["choices"] == ("x", "y")


@dataclass(frozen=True)
class C:
    where: float | None = param(None, "a position or null", kind=float, ge=-10)
    anything: str | None = param(None, "untyped")


def test_nullable_typed_parameter():
    (c,) = parse_params([C], {"where": 3})
    assert c.where == 3.0 and isinstance(c.where, float)
    assert parse_params([C], {"where": None})[0].where is None
    assert parse_params([C], {})[0].where is None
    for bad in ("3", True, -11, float("inf")):
        with pytest.raises(ParameterError, match="where"):
            parse_params([C], {"where": bad})
    assert parse_params([C], {"anything": "x"})[0].anything == "x"
    assert describe_params([C])["where"]["kind"] is float
