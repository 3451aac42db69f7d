"""Packages whose names are imported when first used: importing the package imports none of their modules."""

from __future__ import annotations

import subprocess
import sys

import pytest

LAZY = [  # package, a module behind one of its names, that name
    ("world.analysis", "world.analysis.checkers", "run_checks"),
    ("world.experiments", "world.experiments.compare", "claims"),
]


@pytest.mark.processes  # a fresh interpreter: this one has imported everything
@pytest.mark.parametrize("package, module, name", LAZY)
def test_a_package_imports_a_module_only_when_one_of_its_names_is_used(package, module, name):
    probe = (
        f"import sys, {package} as p; before = {module!r} in sys.modules; f = p.{name}; "
        f"print(before, {module!r} in sys.modules, f is sys.modules[{module!r}].{name}, {name!r} in dir(p))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split() == ["False", "True", "True", "True"]


def test_an_unknown_name_is_an_attribute_error_naming_it():
    import world.analysis

    with pytest.raises(AttributeError, match="module 'world.analysis' has no attribute 'summarise'"):
        world.analysis.summarise  # noqa: B018
    with pytest.raises(ImportError, match="cannot import name 'summarise'"):
        from world.analysis import summarise  # noqa: F401
