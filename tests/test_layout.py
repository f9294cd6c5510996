"""The layout the README shows: a pure core, the wire, the runtime services, the offline tools.

dmpc/ imports only itself (and third-party packages) and reads no environment; schemas/ adds dmpc;
services/ adds schemas but never the offline tools, except the `dmpc` front door (services/cli.py);
tools/ may import anything. No import cycles, counting the imports inside functions. Every module
that runs as a command opens its docstring with that command.
"""

import ast
import itertools
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dmpc", "schemas", "services", "tools")
ALLOWED = {"dmpc": {"dmpc"}, "schemas": {"dmpc", "schemas"}, "services": {"dmpc", "schemas", "services"},
           "tools": set(PACKAGES)}
FRONT_DOOR = "services.cli"


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """Returns the longest prefix of a dotted name that is one of our modules."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in MODULES:
            return ".".join(parts[:k])
    return None


def _imports(module: str) -> set[str]:
    """Returns the modules of ours that `module` imports anywhere in its body (functions included)."""
    tree = ast.parse(MODULES[module].read_text())
    package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        found |= {m for m in map(_resolve, names) if m and m != module}
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def test_every_package_imports_only_the_layers_below_it():
    wrong = [(m, d) for m, deps in GRAPH.items() for d in deps
             if d.split(".")[0] not in ALLOWED[m.split(".")[0]] and m != FRONT_DOOR]
    assert not wrong, f"imports against the layering: {wrong}"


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


def test_the_core_reads_no_environment():
    readers = [m for m in MODULES if m.startswith("dmpc") and
               any(s in MODULES[m].read_text() for s in ("os.environ", "os.getenv", "getenv("))]
    assert not readers, f"dmpc modules reading the environment: {readers}"


COMMANDS = [m for m, p in MODULES.items() if m.split(".")[0] in ("services", "tools")
            and 'if __name__ == "__main__":' in p.read_text()]


@pytest.mark.parametrize("module", COMMANDS)
def test_a_command_module_opens_with_its_command(module):
    doc = ast.get_docstring(ast.parse(MODULES[module].read_text())) or ""
    commands = [line.strip() for line in doc.splitlines()[:12]
                if line.strip().startswith(("dmpc ", "python -m ", "make ", "nice ", "sudo ", ".venv/bin/"))
                or " python -m " in line]
    assert commands, f"{module}: the docstring does not open with the command that runs it:\n{doc[:300]}"


def test_the_layering_test_sees_real_imports():
    assert "dmpc.problem" in GRAPH["dmpc.agent"] and "services.node" in GRAPH["services.agent.main"]
    assert "tools.reproduce.main" in GRAPH["tools.reproduce.report"]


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
