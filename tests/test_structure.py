"""The code's structure: no import cycles between packcool's modules, research code outside the packages."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

import import_cycles  # noqa: E402


def test_the_checker_finds_every_cycle_of_a_small_tree(tmp_path):
    package = tmp_path / "packcool_sim" / "packcool_sim"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from packcool_sim import b\n")
    (package / "b.py").write_text("def f():\n    from packcool_sim.c import g\n")     # an import inside a function
    (package / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import x\n"
                                  "import packcool_sim.b\n")
    graph = import_cycles.import_graph(tmp_path)
    assert graph["packcool_sim.a"] == {"packcool_sim.b"} and graph["packcool_sim.c"] == {"packcool_sim.a", "packcool_sim.b"}
    assert import_cycles.cycles(graph) == [["packcool_sim.b", "packcool_sim.c", "packcool_sim.b"],
                                           ["packcool_sim.a", "packcool_sim.b", "packcool_sim.c", "packcool_sim.a"]]


def test_no_import_cycles_between_the_project_modules():
    assert import_cycles.cycles(import_cycles.import_graph()) == []
    assert len(import_cycles.project_modules()) > 40          # the walk saw the packages


def test_research_code_is_not_in_the_product_packages():
    assert importlib.util.find_spec("packcool_trainer.costate") is None
    assert all("costate" not in imported for imports in import_cycles.import_graph().values() for imported in imports)
    result = subprocess.run([sys.executable, str(REPO / "experiments" / "costate.py"), "--help"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and "generate" in result.stdout, result.stderr
