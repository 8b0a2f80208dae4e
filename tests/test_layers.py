"""The packages form layers that point down: each imports only the packages below it."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "recon", "segmentation", "splatting", "stillsplat")
# what each package may import besides itself
ALLOWED = {
    "common": set(),
    "recon": {"common"},
    "segmentation": {"common", "recon"},
    "splatting": {"common", "recon"},
    "stillsplat": {"common", "recon", "segmentation", "splatting"},
}


def project_imports(path: Path) -> set[str]:
    """The project packages that a module imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found |= {n.split(".")[0] for n in names} & set(PACKAGES)
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_a_package_imports_only_the_layers_below_it(package):
    wrong = {}
    for path in sorted((REPO / package).rglob("*.py")):
        extra = project_imports(path) - ALLOWED[package] - {package}
        if extra:
            wrong[str(path.relative_to(REPO))] = sorted(extra)
    assert not wrong, f"imports that point up or sideways: {wrong}"


def test_the_import_check_sees_function_level_imports(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("import numpy\n\ndef f():\n    from stillsplat.pipeline import Pipeline\n")
    assert project_imports(module) == {"stillsplat"}
