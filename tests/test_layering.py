"""The light library imports without torch; the evaluator never imports the baseline; nothing in
acciturn_data imports builders."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _loads_none_of(imports: str, modules) -> None:
    """Run ``import <imports>`` in a fresh interpreter; fail naming any of ``modules`` it loaded."""
    code = (f"import sys; import {imports}; bad = [m for m in {tuple(modules)!r} if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr


def test_light_modules_import_without_torch():
    _loads_none_of("acciturn_data, acciturn_data.so3, acciturn_data.loader, acciturn_data.pairs, acciturn_data.eval, "
                   "acciturn_data.remote, acciturn_data.downloads, acciturn_data.publish, acciturn_data.verify, "
                   "acciturn_data.testing, acciturn_data.baseline.calibrate, acciturn_data.baseline.commands, "
                   "acciturn_data.baseline.config, "
                   "acciturn_data.cli",
                   ("torch", "torchvision", "acciturn_data.baseline.train", "builders", "pycolmap"))


def test_evaluator_does_not_import_the_baseline():
    for path in (ROOT / "acciturn_data" / "eval").glob("*.py"):
        imports = re.findall(r"^\s*(?:from|import)\s+(\S+)", path.read_text(), re.M)
        assert not any("baseline" in i for i in imports), path


def test_acciturn_data_never_imports_builders():
    for path in (ROOT / "acciturn_data").rglob("*.py"):
        imports = re.findall(r"^\s*(?:from|import)\s+(\S+)", path.read_text(), re.M)
        assert not any(i.startswith("builders") for i in imports), path


# -- the package's import graph ---------------------------------------------------------------

import ast  # noqa: E402

PKG = ROOT / "acciturn_data"
PACKAGES = (ROOT / "acciturn_data", ROOT / "builders")


def _module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(packages=(PKG,), root: Path = ROOT) -> dict:
    """Every import statement in the ``packages`` (folders under ``root``; module level and
    inside functions, so a lazy import counts too), as edges between their modules."""
    modules = {_module_name(p, root): p for pkg in packages for p in Path(pkg).rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
            else:
                continue
            edges |= {t for t in targets if t in modules and t != name}
        graph[name] = edges
    return graph


def find_cycle(graph: dict):
    """One import cycle as a list of modules (first == last), or None."""
    state: dict = {}
    stack: list = []

    def visit(v):
        state[v] = "open"
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == "open":
                return stack[stack.index(w):] + [w]
            if w not in state:
                found = visit(w)
                if found:
                    return found
        stack.pop()
        state[v] = "done"
        return None

    for v in sorted(graph):
        if v not in state:
            found = visit(v)
            if found:
                return found
    return None


def test_find_cycle_sees_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_package_has_no_import_cycle():
    graph = import_graph()
    assert {"acciturn_data.dataset", "acciturn_data.release", "acciturn_data.sources"} <= set(graph)
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


def test_the_library_and_the_builders_have_no_import_cycle():
    graph = import_graph(PACKAGES)
    assert {"builders.experiment", "builders.experiment_report", "builders.sfm.run", "acciturn_data.baseline.train"} <= set(graph)
    assert "builders.experiment_report" in graph["builders.experiment"]  # relative imports resolve
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_the_cycle_check_sees_a_lazy_import_cycle_in_builders(tmp_path):
    """A copy of builders/ in which the report imports the experiment back inside a function
    (the cycle the step table removed) is caught."""
    import shutil

    copy = tmp_path / "builders"
    shutil.copytree(ROOT / "builders", copy, ignore=shutil.ignore_patterns("__pycache__", "recipes"))
    report = copy / "experiment_report.py"
    assert find_cycle(import_graph([copy], root=tmp_path)) is None  # the copy as it was
    report.write_text(report.read_text(encoding="utf-8")
                      + "\n\ndef _back():\n    from .experiment import STEPS\n    return STEPS\n", encoding="utf-8")
    cycle = find_cycle(import_graph([copy], root=tmp_path))
    assert cycle is not None and {"builders.experiment", "builders.experiment_report"} <= set(cycle), cycle


def test_reading_modules_never_import_writing_or_network_modules():
    graph = import_graph()
    reading = ("acciturn_data.format", "acciturn_data.sources", "acciturn_data.release", "acciturn_data.dataset",
               "acciturn_data.schema", "acciturn_data.so3", "acciturn_data.partition", "acciturn_data.hashing",
               "acciturn_data.verify")
    writing = {"acciturn_data.writer", "acciturn_data.publish", "acciturn_data.testing"}
    for name in reading:
        seen, todo = set(), [name]
        while todo:  # everything the module imports, directly or not
            for dep in graph[todo.pop()]:
                if dep not in seen:
                    seen.add(dep)
                    todo.append(dep)
        assert not seen & writing, (name, sorted(seen & writing))
        if name in ("acciturn_data.format", "acciturn_data.schema", "acciturn_data.so3", "acciturn_data.partition",
                    "acciturn_data.hashing"):  # the bottom layer (sources load the remote client only for a URL)
            assert not seen & {"acciturn_data.remote", "acciturn_data.ranged", "acciturn_data.transfer"}, name


def test_import_acciturn_data_loads_no_torch_network_or_writing_module():
    _loads_none_of("acciturn_data", ("torch", "acciturn_data.writer", "acciturn_data.outputs", "acciturn_data.atomic",
                                     "acciturn_data.publish", "acciturn_data.downloads", "acciturn_data.remote",
                                     "acciturn_data.ranged", "acciturn_data.transfer", "urllib.request", "http.client",
                                     "huggingface_hub", "filelock", "tqdm"))
