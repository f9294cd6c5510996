"""The layout the README shows: a pure core, the wire, the services, the operator commands, the training, the tools.

    python -m pytest -q tests/test_layout.py

Each package may import only the layers below it, counting the imports inside functions:
dmpc/ <- schemas/ <- services/common/ <- training/ <- services/ <- commands/ <- tools/. So a service imports
neither the operator commands nor tools; of the services only the codec trainer imports training/; only training/
imports torch; the `dmpc` front door (commands/cli.py) is the one module below tools/ that reaches into them. No
import cycles. Every service folder has the same files, every module that runs as a command opens its docstring
with that command, and a module over LONG_LINES lines says in its docstring why it is one module.
"""

import ast
import itertools
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dmpc", "schemas", "services", "commands", "training", "tools")
# layer -> the layers it may import; a module's layer is its top-level package, but services.common is its own
ALLOWED = {
    "dmpc": {"dmpc"},
    "schemas": {"dmpc", "schemas"},
    "services.common": {"dmpc", "schemas", "services.common"},
    "training": {"dmpc", "schemas", "services.common", "training"},
    "services": {"dmpc", "schemas", "services.common", "services", "training"},  # training: the codec trainer only
    "commands": {"dmpc", "schemas", "services.common", "services", "training", "commands"},
    "tools": {"dmpc", "schemas", "services.common", "services", "training", "commands", "tools"},
}
FRONT_DOOR = "commands.cli"  # `dmpc plot` and `dmpc reproduce` reach into tools/
TRAINER = "services.codec_trainer"
LONG_LINES = 500
LONG_REASON = "Why one module"  # the docstring's paragraph of a module over LONG_LINES lines
# Long modules of work in progress, exempt until they say why or are split (none now).
LONG_PENDING = ()


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _layer(module: str) -> str:
    return "services.common" if module == "services.common" or module.startswith("services.common.") else \
        module.split(".")[0]


def _resolve(name: str) -> str | None:
    """Returns the longest prefix of a dotted name that is one of our modules."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in MODULES:
            return ".".join(parts[:k])
    return None


def _imported_names(module: str) -> set[str]:
    """Returns every dotted name `module` imports anywhere in its body (functions included), relative ones resolved."""
    tree = ast.parse(MODULES[module].read_text())
    package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            names |= {base} | {f"{base}.{a.name}" for a in node.names}
    return names


NAMES = {m: _imported_names(m) for m in MODULES}
GRAPH = {m: {r for r in map(_resolve, names) if r and r != m} for m, names in NAMES.items()}


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def test_every_package_imports_only_the_layers_below_it():
    wrong = [(m, d) for m, deps in GRAPH.items() for d in deps
             if _layer(d) not in ALLOWED[_layer(m)] and not (m == FRONT_DOOR and _layer(d) == "tools")]
    assert not wrong, f"imports against the layering: {wrong}"


def test_services_import_neither_the_operator_commands_nor_tools():
    wrong = [(m, d) for m, deps in GRAPH.items() if _in(m, "services")
             for d in deps if _in(d, "commands") or _in(d, "tools")]
    assert not wrong, f"services importing commands/ or tools/: {wrong}"


def test_of_the_services_only_the_codec_trainer_imports_training():
    wrong = [(m, d) for m, deps in GRAPH.items() if _in(m, "services") and not _in(m, TRAINER)
             for d in deps if _in(d, "training")]
    assert not wrong, f"services other than the codec trainer importing training/: {wrong}"
    assert any(_in(d, "training") for m in MODULES if _in(m, TRAINER) for d in GRAPH[m])  # the rule sees the one


def test_training_uses_no_service_but_their_common_part():
    wrong = [(m, d) for m, deps in GRAPH.items() if _in(m, "training")
             for d in deps if _in(d, "services") and not _in(d, "services.common")]
    assert not wrong, f"training/ importing a service: {wrong}"


def test_only_training_imports_torch():
    users = sorted(m for m, names in NAMES.items() if any(n == "torch" or n.startswith("torch.") for n in names))
    assert users and all(_in(m, "training") for m in users), f"modules outside training/ importing torch: " \
        f"{[m for m in users if not _in(m, 'training')]}"


def test_there_is_no_import_cycle():
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []
    counter = itertools.count()

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = next(counter)
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in GRAPH:
        if v not in index:
            visit(v)
    # a package's __init__ that imports its own submodules is not a cycle worth the name
    cycles = [c for c in cycles if not all(m.startswith(c[0].split(".")[0]) and c[0] in MODULES and
                                            MODULES[c[0]].name == "__init__.py" for m in c)]
    assert not cycles, f"import cycles: {cycles}"


SERVICE_FOLDERS = sorted(p.name for p in (ROOT / "services").iterdir() if (p / "__init__.py").exists() and
                         p.name != "common")


def test_services_holds_the_service_folders_their_common_part_and_nothing_else():
    assert SERVICE_FOLDERS == ["agent", "codec_server", "codec_trainer", "metrics", "ros2_bridge", "router", "simulator"]
    loose = sorted(f"services.{p.stem}" for p in (ROOT / "services").glob("*.py") if p.name != "__init__.py")
    assert not loose, f"modules beside the service folders: {loose}"


@pytest.mark.parametrize("name", SERVICE_FOLDERS)
def test_every_service_folder_has_the_same_files(name):
    folder = ROOT / "services" / name
    assert {"__init__.py", "__main__.py", "config.py", "main.py"} <= {p.name for p in folder.glob("*.py")}
    assert f"from services.{name}.main import cli" in (folder / "__main__.py").read_text()  # python -m services.<name>
    main = ast.parse((folder / "main.py").read_text())
    assert "cli" in {n.name for n in main.body if isinstance(n, ast.FunctionDef)}


def test_the_front_door_runs_each_service_through_its_main_cli():
    from commands.cli import SERVICE_COMMANDS

    for name in SERVICE_FOLDERS:
        assert SERVICE_COMMANDS[name.replace("_", "-")][:2] == (f"services.{name}.main", "cli"), name


def test_the_entry_point_and_the_package_list_cover_the_layout():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert project["project"]["scripts"]["dmpc"] == f"{FRONT_DOOR}:main"
    include = project["tool"]["setuptools"]["packages"]["find"]["include"]
    assert sorted(include) == sorted(f"{p}*" for p in PACKAGES)


COMMANDS = [m for m, p in MODULES.items() if m.split(".")[0] in ("services", "commands", "training", "tools")
            and 'if __name__ == "__main__":' in p.read_text()]


@pytest.mark.parametrize("module", COMMANDS)
def test_a_command_module_opens_with_its_command(module):
    doc = ast.get_docstring(ast.parse(MODULES[module].read_text())) or ""
    commands = [line.strip() for line in doc.splitlines()[:12]
                if line.strip().startswith(("dmpc ", "python -m ", "make ", "nice ", "sudo ", ".venv/bin/"))
                or " python -m " in line]
    assert commands, f"{module}: the docstring does not open with the command that runs it:\n{doc[:300]}"


def test_a_long_module_says_why_it_is_one_module():
    silent = []
    for module, path in MODULES.items():
        lines = len(path.read_text().splitlines())
        if lines > LONG_LINES and not any(_in(module, p) for p in LONG_PENDING):
            if LONG_REASON not in (ast.get_docstring(ast.parse(path.read_text())) or ""):
                silent.append(f"{module} ({lines} lines)")
    assert not silent, f"modules over {LONG_LINES} lines whose docstring has no '{LONG_REASON}' paragraph: {silent}"


def test_the_layering_test_sees_real_imports():
    assert "dmpc.problem" in GRAPH["dmpc.agent"] and "services.common.node" in GRAPH["services.agent.main"]
    assert "tools.reproduce.main" in GRAPH["tools.reproduce.report"]
    assert "training.live" in GRAPH["services.codec_trainer.main"] and "tools.plots" in GRAPH[FRONT_DOOR]
    assert _layer("services.common.node") == "services.common" and _layer("services.agent.main") == "services"


def _machine_paths() -> list[str]:
    """Returns absolute paths of the machine a committed file must not name: this checkout, the home folder, the
    workplace's folder and pytest's and tempfile's scratch folders (they mean nothing on another machine)."""
    home = str(Path.home())
    return sorted({str(ROOT) + "/", "/work/", "/tmp/pytest-of-", "/tmp/tmp"}
                  | ({home + "/"} if home not in ("/", "") else set()))


def test_no_committed_text_file_names_a_path_of_the_machine():
    import subprocess

    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    patterns = [p.encode() for p in _machine_paths()]
    offenders = []
    for name in filter(None, tracked.split(b"\0")):
        path = ROOT / name.decode()
        if path == Path(__file__) or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:  # binary (ONNX, PNG, npz)
            continue
        for lineno, line in enumerate(data.splitlines(), 1):
            hit = next((p for p in patterns if p in line), None)
            if hit:
                offenders.append(f"{name.decode()}:{lineno}: {hit.decode()}")
    assert not offenders, f"committed files naming this machine's paths: {offenders[:10]}"
