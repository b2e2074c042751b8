"""Run time never imports torch: service/ and mapper/ neither import it nor pull it in."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent

RUNTIME_PACKAGES = ("service", "mapper")


def _imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def test_no_runtime_module_imports_torch_or_export() -> None:
    offenders = []
    for package in RUNTIME_PACKAGES:
        for path in sorted((REPO_ROOT / package).rglob("*.py")):
            if path == REPO_ROOT / "service" / "cli.py":  # the CLI's ImportError-guarded optional groups
                continue
            for name in _imported_modules(path):
                # matmap.export is the torch side.
                if name.split(".")[0] == "torch" or name.startswith("matmap.export"):
                    offenders.append(f"{path.relative_to(REPO_ROOT)} imports {name}")
    assert not offenders, "run time must not import torch: " + "; ".join(offenders)


def test_importing_the_runtime_and_cli_loads_no_torch() -> None:
    code = (
        "import sys, pkgutil, importlib\n"
        "from matmap import service, mapper\n"
        "for pkg in (service, mapper):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
        "import matmap.service.cli\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "print('TORCH' if bad else 'CLEAN')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().endswith("CLEAN"), "torch was imported at run time"
