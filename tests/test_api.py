"""The public API stays documented: every exported name has a docstring, and every
parameter of an exported callable (and of its public methods) has its own line in the
numpydoc ``Parameters`` section (numpydoc is not a dependency: a small parser here)."""

from __future__ import annotations

import dataclasses
import inspect
import re
import tomllib
from pathlib import Path

import pytest

import rti_mpc

PUBLIC = [name for name in rti_mpc.__all__ if name != "__version__"]
SECTION_RULE = re.compile(r"^-{3,}$")
# one "name : type" line of a numpydoc section, or several names sharing a description
PARAMETER_LINE = re.compile(r"^(\*{0,2}[A-Za-z_]\w*(?:\s*,\s*\*{0,2}[A-Za-z_]\w*)*)\s*(?::.*)?$")


def numpydoc_section(doc: str, title: str) -> list[str]:
    """The names a numpydoc section documents (``a, b : float`` gives ``a`` and ``b``)."""
    lines = doc.splitlines()
    names: list[str] = []
    for start in range(len(lines) - 1):
        if lines[start].strip() != title or not SECTION_RULE.match(lines[start + 1].strip()):
            continue
        indent = len(lines[start]) - len(lines[start].lstrip())
        for k in range(start + 2, len(lines)):
            line = lines[k]
            if k + 1 < len(lines) and SECTION_RULE.match(lines[k + 1].strip()) and line.strip():
                break  # the next section's title
            if not line.strip() or len(line) - len(line.lstrip()) > indent:
                continue  # a description line
            match = PARAMETER_LINE.match(line.strip())
            if match:
                names += [n.strip().lstrip("*") for n in match.group(1).split(",")]
    return names


def test_the_parser_reads_numpydoc_parameter_lines():
    doc = inspect.cleandoc("""Summary.

    Parameters
    ----------
    a, b : float
        Two numbers [m]; the line ``c : int`` here is a description.
    c : int, optional
    d
        No type.
    *args, **kwargs
        Passed on.

    Returns
    -------
    e : float
    """)
    assert numpydoc_section(doc, "Parameters") == ["a", "b", "c", "d", "args", "kwargs"]
    assert numpydoc_section(doc, "Returns") == ["e"]
    assert numpydoc_section("Summary only.", "Parameters") == []


def _documented_parameters(obj) -> list[tuple[str, str]]:
    """(callable name, parameter) pairs its numpydoc Parameters section does not name."""
    missing = []
    targets = [(obj.__name__, obj)]
    if inspect.isclass(obj):
        targets = [(obj.__name__, obj)] + [
            (f"{obj.__name__}.{n}", m) for n, m in vars(obj).items()
            if inspect.isfunction(m) and not n.startswith("_")
        ]
    for label, target in targets:
        doc = inspect.getdoc(target) or ""
        sections = ["Parameters"]
        if inspect.isclass(target):
            if dataclasses.is_dataclass(target):
                params = [f.name for f in dataclasses.fields(target) if not f.name.startswith("_")]
                sections.append("Attributes")  # a record's fields may be documented as attributes
            elif "__init__" in vars(target):
                params = list(inspect.signature(target.__init__).parameters)[1:]
            else:  # an inherited constructor (exceptions, enums) is documented upstream
                params = []
            doc = doc + "\n\n" + (inspect.getdoc(target.__init__) or "")
        else:
            params = [p for p in inspect.signature(target).parameters if p not in ("self", "cls")]
        documented = {name for section in sections for name in numpydoc_section(doc, section)}
        missing += [(label, p) for p in params if p not in documented]
    return missing


@pytest.mark.parametrize("name", PUBLIC)
def test_exported_name_has_a_docstring(name):
    obj = getattr(rti_mpc, name)
    assert inspect.getdoc(obj), f"rti_mpc.{name} has no docstring"


CALLABLE = [n for n in PUBLIC if callable(getattr(rti_mpc, n))]


@pytest.mark.parametrize("name", CALLABLE)
def test_every_parameter_is_documented(name):
    assert set(_documented_parameters(getattr(rti_mpc, name))) == set()



def test_all_lists_only_what_exists_and_version_is_set():
    for name in rti_mpc.__all__:
        assert hasattr(rti_mpc, name), name
    assert rti_mpc.__version__ == "0.1.0"


def test_readme_names_the_python_the_package_requires():
    root = Path(__file__).resolve().parents[1]
    required = tomllib.loads((root / "pyproject.toml").read_text())["project"]["requires-python"]
    assert required == ">=3.11"
    assert "Python >= 3.11" in (root / "README.md").read_text()
