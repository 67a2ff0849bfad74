"""The package's floors: a module imports only from its own package, lower floors, or
``ctxpose_jax.__version__`` (docs/architecture.md draws the same floors)."""

import ast
import pathlib

import ctxpose_jax

PACKAGE = pathlib.Path(ctxpose_jax.__file__).parent

FLOORS = {
    "utils": 0,
    "lib3d": 0,
    "data": 1,
    "synth": 2,
    "models": 2,
    "pose": 3,
    "segmentation": 3,
    "io": 4,
    "inference": 5,
    "evaluation": 6,
    "config": 7,
    "configs": 8,
    "training": 9,
    "cli": 10,
}


def _imported_parts(path: pathlib.Path):
    """``(line, package or module of ctxpose_jax)`` of every import in ``path``, lazy ones included."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "ctxpose_jax":
            parts = node.module.split(".")
            names = [a.name for a in node.names] if len(parts) == 1 else [parts[1]]
            yield from ((node.lineno, n) for n in names if n != "__version__")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "ctxpose_jax" and len(parts) > 1:
                    yield node.lineno, parts[1]


def test_every_part_of_the_package_has_a_floor():
    parts = {p.name.removesuffix(".py") for p in PACKAGE.iterdir() if p.name != "__init__.py"}
    parts = {p for p in parts if not p.startswith((".", "__"))}
    assert parts == set(FLOORS)


def test_no_import_runs_up_the_floors():
    upward = []
    for path in PACKAGE.rglob("*.py"):
        relative = path.relative_to(PACKAGE)
        if relative == pathlib.Path("__init__.py"):
            continue
        own = relative.parts[0].removesuffix(".py")
        for line, part in _imported_parts(path):
            if part != own and FLOORS[part] >= FLOORS[own]:
                upward.append(f"{relative}:{line} ({own}, floor {FLOORS[own]}) imports {part} (floor {FLOORS[part]})")
    assert not upward, "\n".join(upward)


def test_the_public_face_of_the_package():
    assert {"geometry", "losses", "metrics", "pose_model", "Predictor", "TrainConfig"} <= set(ctxpose_jax.__all__)
    for name in ctxpose_jax.__all__:
        assert getattr(ctxpose_jax, name) is not None
