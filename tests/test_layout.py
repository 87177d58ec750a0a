"""The code's layout as DESIGN.md draws it: imports run one way, with no circle; replay
imports nothing above it; the client never loads the server; modules stay readable in size."""

import ast
import pathlib

import pytest
import tomllib

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "flappy_dist"
MAX_LINES = 750  # any hand-written module
MAX_CLI_LINES = 450  # a file of the command line


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, pathlib.Path]:
    return {module_name(p): p for p in PACKAGE.rglob("*.py") if "proto" not in p.parts}


def imports_of(path: pathlib.Path, known: set[str]) -> set[str]:
    """The flappy_dist modules a file imports, at the top or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from flappy_dist import children` imports the module flappy_dist.children
            submodules = [f"{node.module}.{a.name}" for a in node.names]
            names = [n for n in submodules if n in known] or [node.module]
        else:
            continue
        found |= {n for n in names if n in known}
    return found - {"flappy_dist"}


def graph() -> dict[str, set[str]]:
    """Each module's imports, but of its own packages (Python loads those first anyway)."""
    known = set(modules())
    return {
        name: {i for i in imports_of(path, known) if not f"{name}.".startswith(f"{i}.")}
        for name, path in modules().items()
    }


GRAPH = graph()


def test_no_import_circle():
    done, path = set(), []

    def visit(name):
        if name in path:
            circle = path[path.index(name) :] + [name]
            pytest.fail("import circle: " + " -> ".join(circle))
        if name in done:
            return
        path.append(name)
        for imported in sorted(GRAPH[name]):
            visit(imported)
        path.pop()
        done.add(name)

    for name in sorted(GRAPH):
        visit(name)


# Top to bottom: a module may import its own layer and those below it, never one above.
LAYERS = [
    ("__main__", "cli"),
    ("ablate", "chaos", "launch", "curve", "selection", "bench", "analysis"),  # beyond a process
    ("actor", "learner"),  # the processes
    ("agent", "published", "children", "lab", "crashes"),
    ("config",),
    ("replay", "env"),
    ("proto",),
]


def layer_of(name: str) -> int:
    inner = name.removeprefix("flappy_dist.")
    for i, layer in enumerate(LAYERS):
        if any(inner == part or inner.startswith(f"{part}.") for part in layer):
            return i
    raise AssertionError(f"{name} is in no layer of LAYERS: give it one")


def test_imports_run_down_the_layers():
    for name, imported in GRAPH.items():
        if name == "flappy_dist":
            continue
        up = sorted(i for i in imported if layer_of(i) < layer_of(name))
        assert not up, f"{name} imports {up}, a layer above it"


def test_replay_imports_nothing_above_it():
    for name, imported in GRAPH.items():
        if name.startswith("flappy_dist.replay"):
            above = {i for i in imported if not i.startswith("flappy_dist.replay")}
            assert not above, f"{name} imports {sorted(above)}: replay must not know them"


def reached(name: str) -> set[str]:
    seen, todo = set(), [name]
    while todo:
        for imported in GRAPH[todo.pop()] - seen:
            seen.add(imported)
            todo.append(imported)
    return seen


CONTRACTS = {f"flappy_dist.replay.{name}" for name in ("protocol", "spec", "chunk_codec", "tls")}


def replay_side(name: str) -> str:
    """contracts, storage, server or client (the rest of replay/): where a module lives."""
    if name in CONTRACTS:
        return "contracts"
    for side in ("storage", "server"):
        if name.startswith(f"flappy_dist.replay.{side}"):
            return side
    return "client"


def test_replay_is_laid_out_by_side_with_no_arrow_back_up():
    """The contracts import no other replay module; the storage forms only the contracts; the
    server's part and the client's each the contracts, the storage forms and their own side,
    never the other's."""
    allowed = {
        "contracts": {"contracts"},
        "storage": {"contracts", "storage"},
        "server": {"contracts", "storage", "server"},
        "client": {"contracts", "storage", "client"},
    }
    for name, imported in GRAPH.items():
        if not name.startswith("flappy_dist.replay."):
            continue
        side = replay_side(name)
        wrong = sorted(
            i
            for i in imported
            if i.startswith("flappy_dist.replay.") and replay_side(i) not in allowed[side]
        )
        assert not wrong, f"{name} ({side}) imports {wrong}"


def test_the_actor_side_never_loads_the_server_or_the_sampler():
    for side in ("flappy_dist.replay.client", "flappy_dist.replay.writer"):
        loaded = reached(side)
        server = sorted(m for m in loaded if m.startswith("flappy_dist.replay.server"))
        assert not server, f"{side} loads {server}"
        assert "flappy_dist.replay.sampler" not in loaded, f"{side} loads the sampler (torch)"


def test_the_sampler_does_not_load_the_server():
    loaded = reached("flappy_dist.replay.sampler")
    assert not [m for m in loaded if m.startswith("flappy_dist.replay.server")]


def test_modules_stay_readable_in_size():
    for name, path in modules().items():
        lines = len(path.read_text().splitlines())
        limit = MAX_CLI_LINES if name.startswith("flappy_dist.cli") else MAX_LINES
        assert lines <= limit, f"{path} has {lines} lines, over {limit}: cut it where it reads"


def test_the_wheel_lists_every_package():
    """pyproject.toml names the packages one by one: a new folder must be added there, or the
    wheel (and the Docker image) goes without it."""
    listed = set(
        tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["setuptools"][
            "packages"
        ]
    )
    folders = {module_name(p) for p in PACKAGE.rglob("__init__.py")}
    assert folders <= listed, f"add {sorted(folders - listed)} to pyproject.toml's packages"
