"""The public API stays documented: every exported name has a docstring, and every
parameter of an exported callable (and of its public methods) is named in it."""

from __future__ import annotations

import dataclasses
import inspect

import pytest

import rti_mpc

PUBLIC = [name for name in rti_mpc.__all__ if name != "__version__"]


def _documented_parameters(obj) -> list[tuple[str, str]]:
    """(callable name, parameter) pairs whose parameter its docstring never names."""
    missing = []
    targets = [(obj.__name__, obj)]
    if inspect.isclass(obj):
        targets = [(obj.__name__, obj)] + [
            (f"{obj.__name__}.{n}", m) for n, m in vars(obj).items()
            if inspect.isfunction(m) and not n.startswith("_")
        ]
    for label, target in targets:
        doc = inspect.getdoc(target) or ""
        if inspect.isclass(target):
            if dataclasses.is_dataclass(target):
                params = [f.name for f in dataclasses.fields(target) if not f.name.startswith("_")]
            elif "__init__" in vars(target):
                params = list(inspect.signature(target.__init__).parameters)[1:]
            else:  # an inherited constructor (exceptions, enums) is documented upstream
                params = []
            doc = doc + (inspect.getdoc(target.__init__) or "")
        else:
            params = [p for p in inspect.signature(target).parameters if p not in ("self", "cls")]
        missing += [(label, p) for p in params if p not in doc]
    return missing


@pytest.mark.parametrize("name", PUBLIC)
def test_exported_name_has_a_docstring(name):
    obj = getattr(rti_mpc, name)
    assert inspect.getdoc(obj), f"rti_mpc.{name} has no docstring"


@pytest.mark.parametrize("name", [n for n in PUBLIC if callable(getattr(rti_mpc, n))])
def test_every_parameter_is_documented(name):
    assert _documented_parameters(getattr(rti_mpc, name)) == []


def test_all_lists_only_what_exists_and_version_is_set():
    for name in rti_mpc.__all__:
        assert hasattr(rti_mpc, name), name
    assert rti_mpc.__version__ == "0.1.0"
