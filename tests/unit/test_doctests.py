"""The docstring examples of the engine, the forecasters and the simulators run as tests.

The modules are imported by their installed names (``fmguard.engine.detector``, ...), not by
file path: ``pytest --doctest-modules service/engine`` would import a second copy of the
package as ``service.engine`` next to ``fmguard.engine`` (the folder is not the package name).
"""

from __future__ import annotations

import doctest
import importlib
import io
import pkgutil

import pytest

PACKAGES = ("fmguard.engine", "fmguard.forecasters", "fmguard.simulators")
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def _modules() -> list[str]:
    names = []
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        names.append(pkg_name)
        for info in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
            names.append(info.name)
    return sorted(set(names))


def _tests(name: str) -> list[doctest.DocTest]:
    module = importlib.import_module(name)
    return [t for t in doctest.DocTestFinder().find(module, name) if t.examples]


MODULES = [name for name in _modules() if _tests(name)]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    out = io.StringIO()
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    for test in _tests(name):
        runner.run(test, out=out.write)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, out.getvalue()
    assert result.attempted > 0


def test_the_engine_has_examples():
    """The engine's examples (Algorithm 1 on a short run) are among those that run."""
    assert "fmguard.engine.detector" in MODULES
    assert "fmguard.engine.thresholds" in MODULES
