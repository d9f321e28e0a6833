"""The package's layering (mmn/__init__.py's table) holds in the code: no import cycle, no mmn
import inside a function, every import points down (mmn.layering)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from mmn import layering


def test_the_code_follows_the_layer_table():
    layers, imports = layering.declared_layers(), layering.module_imports()
    assert layering.violations(layers, imports) == []
    assert layering.import_cycles(imports) == []
    placed = {m for members in layers.values() for m in members}
    assert {n for n in imports if "." not in n} - {"__init__", "__main__", "layering"} <= placed


def test_the_checker_finds_what_it_is_for(tmp_path):
    """An upward import, an import inside a function and a cycle, in a package made for it."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("from .high import thing\n")
    (pkg / "high.py").write_text(textwrap.dedent("""\
        from .low import x

        def f():
            from .low import y
            return y
        """))
    imports = layering.module_imports(pkg)
    assert imports["low"].top == {"high"} and imports["high"].inner == [(4, "low")]
    layers = {"bottom": ["low"], "top": ["high"]}
    problems = layering.violations(layers, imports)
    assert "low (bottom) imports high (top): not below it" in problems
    assert "high:4: imports low inside a function" in problems
    assert layering.import_cycles(imports) == [["high", "low", "high"]]
    # within one layer only the modules listed before a module may be imported
    same_layer = layering.violations({"one": ["low", "high"]}, imports)
    assert "low (one) imports high (one): not below it" in same_layer
    assert not any(p.startswith("high (one)") for p in same_layer)


def test_declared_layers_parses_the_package_docstring():
    layers = layering.declared_layers()
    assert list(layers)[0] == "foundations" and list(layers)[-1] == "top"
    assert layers["model"] == ["precision", "network", "checkpoint", "synthetic_triplets"]
    with pytest.raises(StopIteration):
        layering.declared_layers("no table here")


def test_import_mmn_and_help_stay_light():
    """``import mmn`` and ``python -m mmn --help`` import no stage module and no torch."""
    code = ("import sys, mmn, mmn.cli; mmn.cli.main(['--help']); "
            "print(sorted(m for m in sys.modules if m.startswith('mmn.') or m == 'torch'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    loaded = eval(out.strip().splitlines()[-1])
    assert "torch" not in loaded and set(loaded) <= {"mmn.cli", "mmn.errors", "mmn.utils"}


def test_layering_script_prints_the_table(capsys):
    assert layering.main([]) == 0
    out = capsys.readouterr().out
    assert "every import follows the layer table" in out and "checkpoint" in out
