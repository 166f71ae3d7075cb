"""The package's layout: which module may import which, and each module importable on its own."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import sb3_meso
from sb3_meso.version import code_digest, is_training_code, training_code_digest

PACKAGE_DIR = Path(sb3_meso.__file__).parent


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(path): path for path in sorted(PACKAGE_DIR.rglob("*.py"))}


def imported_modules(path: Path) -> set[str]:
    """The package's modules that ``path`` imports, anywhere in the file (function-level imports included)."""
    imported = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # ``from package import module`` imports the module; ``from module import name`` the module
            names = [f"{node.module}.{alias.name}" for alias in node.names] + [node.module]
        else:
            continue
        imported.update(name for name in names if name in MODULES)
    # ``from a.b import c`` where c is a module: the edge is to a.b.c, not (also) to the package a.b
    return {name for name in imported if not any(other.startswith(name + ".") for other in imported)}


IMPORTS = {name: imported_modules(path) for name, path in MODULES.items()}


def algorithm_folders() -> set[str]:
    """The sub-packages that define a MeSO algorithm class (a subclass of ``MeSOMixin``)."""
    folders = set()
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and any(getattr(base, "id", None) == "MeSOMixin" for base in node.bases):
                folders.add(name.rsplit(".", 1)[0])
    return folders


def folder_of(module: str) -> str:
    return module if MODULES[module].name == "__init__.py" else module.rsplit(".", 1)[0]


def test_the_algorithm_folders_are_found():
    assert algorithm_folders() == {"sb3_meso.meso", "sb3_meso.meso_tqc", "sb3_meso.meso_crossq"}


def layout_violations(imports: dict[str, set[str]], folders: set[str]) -> list[str]:
    """Arrows from ``common/`` to an algorithm folder, and between two algorithm folders."""
    wrong = []
    for module, imported in imports.items():
        source = folder_of(module)
        for target in imported:
            target_folder = folder_of(target)
            if source == "sb3_meso.common" and target_folder in folders:
                wrong.append(f"{module} -> {target} (common/ imports an algorithm)")
            if source in folders and target_folder in folders and target_folder != source:
                wrong.append(f"{module} -> {target} (sideways between algorithms)")
    return wrong


def import_cycles(imports: dict[str, set[str]]) -> list[str]:
    """The cycles a depth-first search over the imports meets (a back edge is a cycle)."""
    state: dict[str, str] = {}
    cycles = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for target in sorted(imports[module]):
            if state.get(target) == "open":
                cycles.append(" -> ".join([*path[path.index(target) :], target]))
            elif target not in state:
                visit(target, [*path, target])
        state[module] = "done"

    for module in imports:
        if module not in state:
            visit(module, [module])
    return cycles


def test_common_imports_no_algorithm_folder_and_algorithm_folders_not_each_other():
    assert layout_violations(IMPORTS, algorithm_folders()) == []


def test_no_import_cycle():
    assert import_cycles(IMPORTS) == []


def test_the_checks_catch_a_wrong_arrow_and_a_cycle():
    backwards = {**IMPORTS, "sb3_meso.common.objective": {"sb3_meso.meso.policies"}}
    sideways = {**IMPORTS, "sb3_meso.meso_tqc.meso_tqc": {"sb3_meso.meso.meso"}}
    folders = algorithm_folders()
    assert layout_violations(backwards, folders) == [
        "sb3_meso.common.objective -> sb3_meso.meso.policies (common/ imports an algorithm)"
    ]
    assert layout_violations(sideways, folders) == [
        "sb3_meso.meso_tqc.meso_tqc -> sb3_meso.meso.meso (sideways between algorithms)"
    ]
    assert import_cycles({**IMPORTS, "sb3_meso.common.objective": {"sb3_meso.common.mixin"}}) != []


def test_the_checks_see_imports():
    """The scan is not blind: it finds the arrows that do exist."""
    assert "sb3_meso.common.mixin" in IMPORTS["sb3_meso.meso.meso"]
    assert "sb3_meso.common.objective" in IMPORTS["sb3_meso.meso_tqc.meso_tqc"]
    assert "sb3_meso.common.compilation" in IMPORTS["sb3_meso.common.mixin"]


# What the reading and planning side of experiments/ must not reach, through any chain of imports (function-level
# ones included): the report and the store read results without the training stack (the callbacks load torch,
# gymnasium and SB3), and planning a grid does not depend on running one
FORBIDDEN = {
    "sb3_meso.experiments.report": {"sb3_meso.callbacks"},
    "sb3_meso.experiments.store": {"sb3_meso.callbacks"},
    "sb3_meso.experiments.grid": {"sb3_meso.experiments.runner"},
}


def reachable(imports: dict[str, set[str]], module: str) -> set[str]:
    """Every module of the package that ``module`` imports, directly or through others."""
    seen: set[str] = set()
    todo = [module]
    while todo:
        for target in imports[todo.pop()] - seen:
            seen.add(target)
            todo.append(target)
    return seen


def forbidden_arrows(imports: dict[str, set[str]]) -> list[str]:
    return [
        f"{module} reaches {target}"
        for module, targets in FORBIDDEN.items()
        for target in sorted(targets & reachable(imports, module))
    ]


def test_report_and_store_reach_no_callbacks_and_grid_no_runner():
    assert forbidden_arrows(IMPORTS) == []
    # The check sees an arrow two steps away
    through_runs = {
        **IMPORTS,
        "sb3_meso.experiments.report.runs": IMPORTS["sb3_meso.experiments.report.runs"] | {"sb3_meso.callbacks"},
    }
    assert forbidden_arrows(through_runs) == ["sb3_meso.experiments.report reaches sb3_meso.callbacks"]


# Imported first in a fresh interpreter, with matplotlib's backend set beforehand to one the report does not use
FRESH_IMPORT = """
import sys, matplotlib
matplotlib.use("svg")
import sb3_meso.experiments.{module}
watched = ("torch", "sb3_meso.callbacks", "sb3_meso.experiments.runner", "matplotlib.pyplot")
loaded = [name for name in watched if name in sys.modules]
print(loaded, matplotlib.get_backend())
"""


@pytest.mark.parametrize(
    "module, loaded",
    [
        # The report draws on Figure objects: no pyplot, no backend switched at import
        ("report", "[] svg"),
        ("store", "[] svg"),
        ("grid", "[] svg"),
    ],
)
def test_importing_loads_no_training_stack_and_keeps_the_backend(module, loaded):
    code = FRESH_IMPORT.format(module=module)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == loaded


def test_a_report_s_data_reads_with_the_standard_library_only():
    """``benchmarks/at_a_glance.py`` reads ``report.json`` with the machine's Python, before any install."""
    code = (
        "import sys\n"
        "from sb3_meso.experiments.report.data import read_report_data\n"
        "print([name for name in ('numpy', 'pandas', 'matplotlib', 'yaml', 'torch') if name in sys.modules])\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


# Each module is imported first in a process of its own, forked from one that has loaded the third-party libraries
# but no sb3_meso module: an import cycle inside the package shows as it would in a fresh interpreter, and the
# children do not each pay for importing torch again.
FORKED_IMPORTS = """
import importlib, os, sys
import gymnasium, numpy, pandas, sb3_contrib, stable_baselines3, torch, yaml
assert not [name for name in sys.modules if name.startswith("sb3_meso")]
for module in sys.argv[1:]:
    pid = os.fork()
    if pid == 0:
        try:
            importlib.import_module(module)
        except BaseException as error:
            print(f"{module}: {type(error).__name__}: {error}", file=sys.stderr, flush=True)
            os._exit(1)
        os._exit(0)
    if os.waitpid(pid, 0)[1] != 0:
        print(module, flush=True)
"""


def test_each_module_imports_on_its_own():
    result = subprocess.run(
        [sys.executable, "-c", FORKED_IMPORTS, *sorted(MODULES)], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout == "", f"modules that fail when imported first:\n{result.stdout}{result.stderr}"


def test_import_loads_no_compiler():
    compiler = "('functorch.compile', 'torch._inductor', 'torch._dynamo')"
    code = (
        "import sys\n"
        "from sb3_meso import MeSO\n"
        f"print([m for m in {compiler} if m in sys.modules])\n"
        "MeSO('MlpPolicy', 'Pendulum-v1', compile_update=False)\n"
        # torch's optimizers load dynamo themselves (SB3's SAC does the same); the compiler's partitioner stays out
        "print('functorch.compile' in sys.modules)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split("\n")[:2] == ["[]", "False"]


# The modules that only read, present, schedule or store results: an edit to them must keep the digest (a new module
# is training code only once TRAINING_CODE names it, so this list says which modules were looked at and left out)
NOT_TRAINING_CODE = {
    "__init__.py",
    "cli.py",
    "enjoy.py",
    "evaluation_files.py",
    "experiments/__init__.py",
    "experiments/arguments.py",
    "experiments/backends.py",
    "experiments/budgets.py",
    "experiments/compare.py",
    "experiments/cost.py",
    "experiments/evaluation.py",
    "experiments/grid.py",
    "experiments/reference_scores.py",
    "experiments/report/__init__.py",
    "experiments/report/__main__.py",
    "experiments/report/aggregate.py",
    "experiments/report/build.py",
    "experiments/report/claims.py",
    "experiments/report/cli.py",
    "experiments/report/data.py",
    "experiments/report/figures.py",
    "experiments/report/markdown.py",
    "experiments/report/plan.py",
    "experiments/report/runs.py",
    "experiments/report/stats.py",
    "experiments/report/summary.py",
    "experiments/store.py",
    "experiments/training_checks.py",
    "files.py",
    "version.py",
}
PACKAGE_FILES = sorted(path.relative_to(PACKAGE_DIR).as_posix() for path in PACKAGE_DIR.rglob("*.py"))


def test_every_module_is_training_code_or_named_as_not():
    assert {name for name in PACKAGE_FILES if not is_training_code(name)} == NOT_TRAINING_CODE
    assert training_code_digest() == code_digest(PACKAGE_DIR)


@pytest.fixture(scope="module")
def package_copy(tmp_path_factory):
    copy = tmp_path_factory.mktemp("package") / "sb3_meso"
    shutil.copytree(PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    return copy


@pytest.mark.parametrize("module", PACKAGE_FILES)
def test_the_training_code_digest_follows_the_training_code_only(package_copy, module):
    """An edit to a training module changes the digest that run.json and checkpoints record; any other edit does not."""
    original = code_digest(package_copy)
    path = package_copy / module
    text = path.read_bytes()
    try:
        path.write_bytes(text + b"\n# an edit\n")
        assert (code_digest(package_copy) != original) == (module not in NOT_TRAINING_CODE)
    finally:
        path.write_bytes(text)


def test_the_digest_of_an_installed_package_is_the_source_s(tmp_path):
    """The digest is computed the same way in another process, from the package's files."""
    code = "from sb3_meso.version import code_digest, is_training_code, training_code_digest; print(training_code_digest())"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.strip() == training_code_digest()


def test_one_atomic_writer_of_the_standard_library_serves_the_report_the_store_and_the_checkpoints():
    """``sb3_meso.files`` writes every file the report, the store, the runner and the checkpoints write atomically."""
    writers = {module for module, imported in IMPORTS.items() if "sb3_meso.files" in imported}
    assert {
        "sb3_meso.checkpoint",
        "sb3_meso.experiments.store",
        "sb3_meso.experiments.report.build",
        "sb3_meso.experiments.report.figures",
        "sb3_meso.experiments.runner",
    } <= writers
    # Importable from checkpoint.py without the experiments' libraries (nor any other but the standard library's)
    tree = ast.parse(MODULES["sb3_meso.files"].read_text())
    imported = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert {name.split(".")[0] for name in imported} <= set(sys.stdlib_module_names) | {"__future__"}
