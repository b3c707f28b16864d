"""Every function of the package, the experiments and the benchmarks fits on a screen or two, and
every module stays readable: no function over `MAX_FUNCTION_LINES`, no module over `MAX_MODULE_LINES`.

A function's length runs from its first decorator to its last line, nested functions included
(each nested function is measured on its own too). Nothing is exempt: the failure names each
function or module that is over its limit.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHECKED = ("lidarup_jax", "experiments", "benchmarks")
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 600


def _sources():
    for top in CHECKED:
        yield from sorted((ROOT / top).rglob("*.py"))


def _long_functions(path: Path, root: Path = ROOT) -> list[str]:
    """'path:line name (n lines)' (path relative to ``root``) for each function of ``path`` longer
    than MAX_FUNCTION_LINES."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            start = min([node.lineno] + [d.lineno for d in node.decorator_list])
            n = node.end_lineno - start + 1
            if n > MAX_FUNCTION_LINES:
                out.append(f"{path.relative_to(root)}:{start} {node.name} ({n} lines)")
    return out


def test_the_walk_finds_the_code():
    files = {p.relative_to(ROOT).as_posix() for p in _sources()}
    assert {"lidarup_jax/cloud.py", "experiments/train.py", "benchmarks/speed.py", "lidarup_jax/model/unet.py"} <= files


def test_no_function_is_over_80_lines():
    long = [entry for path in _sources() for entry in _long_functions(path)]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them into named helpers):\n" + "\n".join(long)


def test_no_module_is_over_600_lines():
    long = [f"{p.relative_to(ROOT)} ({n} lines)" for p in _sources()
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not long, f"modules over {MAX_MODULE_LINES} lines (split them by concern):\n" + "\n".join(long)


def test_the_measure_counts_decorators_and_nested_functions(tmp_path):
    lines = [f"x{i} = {i}" for i in range(MAX_FUNCTION_LINES - 2)] + ["return 0"]

    def write(name, text):
        (tmp_path / name).write_text(text)
        return _long_functions(tmp_path / name, tmp_path)

    body = "".join(f"    {line}\n" for line in lines)
    assert write("ok.py", "def f():\n" + body) == []  # exactly MAX_FUNCTION_LINES lines
    assert write("decorated.py", "@staticmethod\ndef f():\n" + body) == [
        f"decorated.py:1 f ({MAX_FUNCTION_LINES + 1} lines)"]
    inner = "".join(f"        {line}\n" for line in lines)  # inner: MAX_FUNCTION_LINES lines, outer: 2 more
    assert write("nested.py", "def outer():\n    def inner():\n" + inner + "    return inner\n") == [
        f"nested.py:1 outer ({MAX_FUNCTION_LINES + 2} lines)"]
