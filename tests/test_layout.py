"""The package's layout rules, read from the source (every import, the function-level ones included):

* no import cycle between the package's modules;
* the readers of the shard format (``visionpad.datasets``, ``visionpad.shards``) import nothing of the writer
  (``visionpad.prep``), and neither does a loader worker that imports the dataset;
* inside the folders that pyproject's ``package-dir`` maps under ``visionpad`` (``prep/``, ``datasets/``, ``train/``),
  imports of those packages are relative, so that tools reading imports from file paths can follow them;
* the task names come from one registry (the folders of ``train/tasks``), which the CLI reads.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAPPED = {"visionpad.prep": ROOT / "prep", "visionpad.datasets": ROOT / "datasets", "visionpad.train": ROOT / "train"}


def _modules() -> dict[str, Path]:
    """Every module of the package (``visionpad.x.y``) and its file, with the package-dir mapping."""
    out = {}
    for base, folder in [("visionpad", ROOT / "visionpad"), *MAPPED.items()]:
        for p in folder.rglob("*.py"):
            parts = list(p.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([base, *parts])] = p
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported package module, line) for every import statement of a module, at any depth."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            for a in node.names:  # `from pkg import mod` imports the module pkg.mod
                found.append((f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base, node.lineno))
    return [(m, ln) for m, ln in found if m in MODULES]


def test_the_module_list_is_the_package():
    assert "visionpad.shards.index" in MODULES and "visionpad.datasets.adjacent" in MODULES
    assert "visionpad.train.tasks.detection.task" in MODULES and "visionpad.prep.run" in MODULES


def test_no_import_cycle_including_function_level_imports():
    graph = {m: sorted({i for i, _ in _imports(m, p)} - {m}) for m, p in MODULES.items()}
    # Tarjan's strongly connected components: a component of more than one module is a cycle
    index, low, stack, on, sccs = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            sccs.append(comp)

    sys.setrecursionlimit(10000)
    for v in graph:
        if v not in index:
            visit(v)
    cycles = [sorted(c) for c in sccs if len(c) > 1]
    assert not cycles, cycles


def _closure(start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        todo += [i for i, _ in _imports(m, MODULES[m])]
    return seen


def test_shard_readers_import_nothing_of_the_writer():
    for reader in [m for m in MODULES if m.startswith(("visionpad.datasets", "visionpad.shards"))]:
        writer = sorted(m for m in _closure(reader) if m.startswith("visionpad.prep"))
        assert not writer, (reader, writer)
    # and what a loader worker really loads when it imports the dataset
    code = ("import sys, visionpad.datasets.adjacent; "
            "print(sorted(m for m in sys.modules if m.startswith('visionpad.prep')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]", out


def test_mapped_packages_import_each_other_relatively():
    absolute = []
    for name, path in MODULES.items():
        if not name.startswith(tuple(MAPPED)):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and not node.level else []
            absolute += [f"{path.relative_to(ROOT)}:{node.lineno} {m}" for m in mods if m and m.startswith(tuple(MAPPED))]
    assert not absolute, absolute


def test_the_task_names_are_one_list():
    """The registry (the folders of train/tasks) is the only list: the CLI's choices and help derive from it."""
    from visionpad.cli.main import COMMANDS, build_parser
    from visionpad.train.tasks import finetune_task_names, get_task, task_names

    folders = {p.parent.name for p in (Path(__file__).parents[1] / "train" / "tasks").glob("*/task.py")}
    assert set(task_names()) == folders and task_names()[0] == "pretrain"   # every task folder, pre-training first
    assert all(get_task(n).name == n for n in task_names())
    assert finetune_task_names() == task_names()[1:]
    finetune = build_parser("finetune")._subparsers._group_actions[0].choices["finetune"]
    choices = next(a.choices for a in finetune._actions if a.dest == "task")
    assert tuple(choices) == finetune_task_names()
    assert all(n in COMMANDS["finetune"][1] for n in finetune_task_names())


def test_no_function_of_the_package_is_80_lines_or_longer():
    long = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 >= 80:
                long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1})")
    assert not long, long


def test_the_cli_and_config_show_list_exactly_the_registered_tasks(capsys):
    import pytest

    from visionpad.cli.main import main
    from visionpad.train.tasks import finetune_task_names, task_names

    with pytest.raises(SystemExit):
        main(["--help"])
    top = " ".join(capsys.readouterr().out.split())
    assert f"fine-tune on a downstream task ({', '.join(finetune_task_names())})" in top
    with pytest.raises(SystemExit):
        main(["finetune", "--help"])
    assert "{" + ",".join(finetune_task_names()) + "}" in capsys.readouterr().out
    assert main(["config", "show"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("task = "))
    assert line.endswith(": " + " | ".join(task_names()))


def test_the_config_imports_nothing_of_the_other_packages():
    own = sorted(m for m, _ in _imports("visionpad.config", MODULES["visionpad.config"]))
    assert own == ["visionpad.io_utils"], own
