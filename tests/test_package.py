"""The package as a dependency: importing it changes nothing global."""
import os
import pathlib
import stat
import subprocess
import sys
import tempfile

import jax
import pytest

from egp_jax import xla_setup

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_importing_the_library_leaves_xla_flags_and_the_compilation_cache_alone():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["EGP_COMPILATION_CACHE"] = str(REPO / "must-not-appear")  # read by the CLI's commands only
    code = ("import os, jax, egp_jax, egp_jax.agent.rollout, egp_jax.training.train, egp_jax.viz, egp_jax.cli; "
            "print(repr(os.environ.get('XLA_FLAGS')), repr(jax.config.jax_compilation_cache_dir))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "None None"
    assert not (REPO / "must-not-appear").exists()
    code = "import os; from egp_jax import xla_setup; xla_setup.single_threaded_eigen(); print(os.environ['XLA_FLAGS'])"
    out = subprocess.run([sys.executable, "-c", code], env=dict(env, XLA_FLAGS="--xla_dump_to=/tmp/x"),
                         capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["--xla_dump_to=/tmp/x", "--xla_cpu_multi_thread_eigen=false"]


def test_the_tests_compile_into_a_private_folder_of_their_own(xla_cache):
    """tests/conftest.py: one folder per session, made by mkdtemp (owner-only, an unpredictable
    name), and the folder the CLI's commands would use in this process too (so that a test that
    calls `egp_jax.cli.main` never writes to the user's ~/.cache/egp_jax)."""
    if xla_cache is None:
        pytest.skip("EGP_TEST_XLA_CACHE is empty: the session runs without a compilation cache")
    folder = pathlib.Path(xla_cache)
    assert jax.config.jax_compilation_cache_dir == xla_cache == os.environ["EGP_COMPILATION_CACHE"]
    assert xla_setup.enable_default_compilation_cache() == xla_cache  # what the CLI's commands call
    user_cache = pathlib.Path("~/.cache/egp_jax").expanduser()
    assert folder != user_cache and user_cache not in folder.parents
    if folder.parent == pathlib.Path(tempfile.gettempdir()) and folder.name.startswith("egp_jax_test_xla_"):
        # Made by conftest.py (not a folder named by EGP_TEST_XLA_CACHE): private, not a fixed name.
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
        assert folder.name != "egp_jax_test_xla_cache"


def test_the_cli_cache_defaults_to_the_user_cache_and_turns_off_when_empty(monkeypatch, tmp_path):
    turned_on = []
    monkeypatch.setattr(xla_setup, "enable_compilation_cache", turned_on.append)  # nothing global changes
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("EGP_COMPILATION_CACHE")
    assert xla_setup.enable_default_compilation_cache() == str(tmp_path / ".cache" / "egp_jax" / "xla")
    monkeypatch.setenv("EGP_COMPILATION_CACHE", "")
    assert xla_setup.enable_default_compilation_cache() is None
    monkeypatch.setenv("EGP_COMPILATION_CACHE", str(tmp_path / "mine"))
    assert xla_setup.enable_default_compilation_cache() == str(tmp_path / "mine")
    assert turned_on == [str(tmp_path / ".cache" / "egp_jax" / "xla"), str(tmp_path / "mine")]


# ---------------------------------------------------------------------------------------------
# Layers, stated once: a module imports only from its own layer or those below it, never up,
# and nothing imports in a circle (within a layer either). From the bottom: foundations (errors,
# files, provenance, device meshes), the world and its data, the evolving graph and planner, the
# agent and its rollout, configs and presets, evaluation (metrics, scoring, split evaluation),
# training (the step, run folders, checkpoints, the loop, run-level evaluation), pictures, the
# command line.

import ast  # noqa: E402

LAYERS = (
    ("errors", "initializers", "xla_setup", "compiled", "fileio", "provenance", "parallel"),
    ("env",),
    ("planning",),
    ("agent",),
    ("config", "presets"),
    ("evaluation",),
    ("training",),
    ("viz",),
    ("cli", "__main__"),
)
PACKAGE = REPO / "egp_jax"


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> int:
    best, depth = None, -1
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and name.count(".") > depth:
                best, depth = i, name.count(".")
    if best is None:
        raise AssertionError(f"egp_jax.{module} is in no layer of tests/test_package.py: place it")
    return best


def _imports(path: pathlib.Path) -> set[str]:
    """The egp_jax modules a file imports (a `from egp_jax.x import y` names module x.y when
    y is a module, else x)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "egp_jax":
            base = node.module.removeprefix("egp_jax").lstrip(".")
            for alias in node.names:
                full = f"{base}.{alias.name}".lstrip(".")
                is_module = (PACKAGE / full.replace(".", "/")).with_suffix(".py").is_file() or (
                    PACKAGE / full.replace(".", "/")).is_dir()
                out.add(full if is_module else base)
        elif isinstance(node, ast.Import):
            out.update(a.name.removeprefix("egp_jax.") for a in node.names if a.name.startswith("egp_jax."))
    out.discard("")
    return out


def test_imports_follow_the_layers():
    graph = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        module = _module_name(path)
        if module == "":  # the package face re-exports from anywhere
            continue
        graph[module] = _imports(path)
        for target in graph[module]:
            assert _layer(target) <= _layer(module), (
                f"egp_jax.{module} (layer {_layer(module)}) imports egp_jax.{target} (layer {_layer(target)})")
    # No circles, within a layer either (depth-first search).
    state: dict[str, int] = {}

    def visit(module, trail):
        state[module] = 1
        for target in graph.get(module, ()):
            target = target if target in graph else next((m for m in graph if target.startswith(m + ".")), target)
            if state.get(target) == 1:
                raise AssertionError("import circle: " + " -> ".join([*trail, module, target]))
            if state.get(target) is None and target in graph:
                visit(target, [*trail, module])
        state[module] = 2

    for module in graph:
        if module not in state:
            visit(module, [])


def test_no_module_uses_another_modules_private_names():
    offences = []
    for path in sorted([*PACKAGE.rglob("*.py"), *(REPO / "experiments").rglob("*.py")]):
        tree = ast.parse(path.read_text())
        modules = set()  # local names bound to project modules
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in ("egp_jax", "experiments"):
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        offences.append(f"{path.relative_to(REPO)}: from {node.module} import {alias.name}")
                    modules.add(alias.asname or alias.name)
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] in ("egp_jax", "experiments") and alias.asname:
                        modules.add(alias.asname)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                offences.append(f"{path.relative_to(REPO)}:{node.lineno}: {node.value.id}.{node.attr}")
    assert not offences, "\n".join(offences)


# ---------------------------------------------------------------------------------------------
# Curated names: every module of the package and the experiments states its public names
# (`__all__`), each of them defined there, and a shared type alias is defined once.

MODULES = sorted(p for p in [*PACKAGE.rglob("*.py"), *(REPO / "experiments").rglob("*.py")] if p.name != "__main__.py")


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.relative_to(REPO).as_posix())
def test_every_module_states_its_public_names(path):
    tree = ast.parse(path.read_text())
    stated = [n for n in tree.body if isinstance(n, ast.Assign) and any(
        isinstance(t, ast.Name) and t.id == "__all__" for t in n.targets)]
    assert stated, f"{path.relative_to(REPO)} defines no __all__"
    names = ast.literal_eval(stated[-1].value)
    assert len(set(names)) == len(names), f"{path.relative_to(REPO)}: __all__ names one twice"
    bound = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            bound.add(node.name)
        elif isinstance(node, ast.Assign):
            bound.update(t.id for t in node.targets if isinstance(t, ast.Name))
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            bound.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            bound.update((a.asname or a.name).split(".")[0] for a in node.names)
    if path.name == "__init__.py":  # a package may also state its submodules
        bound.update(q.stem if q.is_file() else q.name for q in path.parent.iterdir())
    missing = sorted(set(names) - bound)
    assert not missing, f"{path.relative_to(REPO)}: __all__ names what it does not define: {missing}"


def test_the_parameter_tree_type_is_defined_once():
    defining = [p.relative_to(REPO).as_posix() for p in MODULES
                if any(isinstance(n, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "Params" for t in n.targets)
                       for n in ast.parse(p.read_text()).body)]
    assert defining == ["egp_jax/agent/networks.py"], defining
