"""The text a user reads names code that exists: every ``ctxpose_jax`` name in the README, the docs
and the model cards imports, and so does every name their Python examples take from the package."""

import ast
import importlib
import pathlib
import pkgutil
import re

import pytest

import ctxpose_jax
from ctxpose_jax import config

ROOT = pathlib.Path(__file__).resolve().parents[1]
TEXTS = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), *sorted((ROOT / "models").glob("*/*.md"))]
#: what a backquoted ``name.attr`` may be besides a module's attribute: a file name, a config field
NOT_CODE = {"py", "json", "jsonl", "md", "png", "csv", "npz", "txt", "ply", "pth", "msgpack", "yml", "toml", "sh"}
CONFIG_SECTIONS = set(config.TrainConfig._fields) | {"segmenter", "network", "real", "photometric"}
EXAMPLE_VARIABLES = {"predictor"}  #: instances the examples name like a module


def _modules() -> dict[str, list[str]]:
    """Each module's last name -> its dotted names in the package."""
    names: dict[str, list[str]] = {}
    for info in pkgutil.walk_packages(ctxpose_jax.__path__, "ctxpose_jax."):
        names.setdefault(info.name.rsplit(".", 1)[-1], []).append(info.name)
    return names


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        for part in parts[k:]:
            if not hasattr(obj, part):
                return False
            obj = getattr(obj, part)
        return True
    return False


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def _names_in_example(source: str) -> list[str]:
    """The dotted ``ctxpose_jax`` names a Python example uses: what it imports, and the attributes
    it takes from a module it imported."""
    tree = ast.parse(source)
    modules, used = {}, []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ctxpose_jax"):
            for alias in node.names:
                dotted = f"{node.module}.{alias.name}"
                used.append(dotted)
                try:
                    importlib.import_module(dotted)
                    modules[alias.asname or alias.name] = dotted
                except ImportError:
                    pass
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("ctxpose_jax"):
                    used.append(alias.name)
                    modules[alias.asname or alias.name.split(".")[0]] = alias.asname and alias.name or "ctxpose_jax"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules:
            used.append(f"{modules[node.value.id]}.{node.attr}")
    return used


def _references(path: pathlib.Path) -> list[str]:
    text, modules = path.read_text(), _modules()
    names = re.findall(r"ctxpose_jax(?:\.\w+)+", text)
    for block in _python_blocks(text):
        names += _names_in_example(block)
    for short, attr in re.findall(r"`(\w+)\.(\w+)[`(]", text):
        if (
            short in modules
            and len(modules[short]) == 1
            and attr not in NOT_CODE
            and short not in CONFIG_SECTIONS | EXAMPLE_VARIABLES
        ):
            names.append(f"{modules[short][0]}.{attr}")
    return sorted(set(names))


@pytest.mark.parametrize("path", TEXTS, ids=[str(p.relative_to(ROOT)) for p in TEXTS])
def test_every_package_name_a_text_mentions_exists(path):
    missing = [name for name in _references(path) if not _resolves(name)]
    assert not missing, f"{path.relative_to(ROOT)} names what the package does not have: {missing}"


def test_the_check_finds_a_name_that_does_not_exist(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("Use `metrics.no_such_metric` or\n\n```python\nfrom ctxpose_jax.evaluation import metrics\n"
                    "metrics.add_s_typo(R, t)\n```\n")  # fmt: skip
    assert {"ctxpose_jax.evaluation.metrics.no_such_metric", "ctxpose_jax.evaluation.metrics.add_s_typo"} <= set(
        _references(page)
    )
    assert not _resolves("ctxpose_jax.evaluation.metrics.add_s_typo") and _resolves(
        "ctxpose_jax.evaluation.metrics.add"
    )


def _records_tool():
    import importlib.util

    spec = importlib.util.spec_from_file_location("records_render", ROOT / "docs" / "records" / "render.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_figure_agrees_with_its_record():
    """The tables rendered from docs/records/ are what the texts hold, and every text that cites a
    record holds its figures (``python docs/records/render.py`` rebuilds the tables)."""
    tool = _records_tool()
    assert tool.disagreements(tool.load_records()) == []


def test_a_figure_changed_in_a_table_or_a_citing_text_is_found(tmp_path):
    import shutil

    tool = _records_tool()
    records = tool.load_records()
    (tmp_path / "docs").mkdir()
    shutil.copytree(ROOT / "models", tmp_path / "models", ignore=shutil.ignore_patterns("model", "segmenter"))
    readme = (ROOT / "README.md").read_text()
    assert "77.4 % mean ADD(-S)" in readme
    (tmp_path / "README.md").write_text(readme.replace("77.4 % mean ADD(-S)", "78.4 % mean ADD(-S)"))
    config = tmp_path / "ctxpose_jax" / "configs" / "demo.py"
    config.parent.mkdir(parents=True)
    config.write_text((ROOT / "ctxpose_jax" / "configs" / "demo.py").read_text().replace("77.4 %", "78.4 %"))
    found = tool.disagreements(records, tmp_path)
    assert "README.md: a records table differs from its records" in found
    assert any(line.startswith("ctxpose_jax/configs/demo.py: cites record demo but lacks ['77.4 %']") for line in found)
