"""Run time never loads torch: importing every runtime module (and the CLI) pulls no torch in.
The source-level rules (no torch/export/devkit imports, no circles) are tests/test_import_graph.py."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def test_importing_the_runtime_and_cli_loads_no_torch() -> None:
    code = (
        "import sys, pkgutil, importlib\n"
        "from matmap import service, mapper, client, v1\n"
        "for pkg in (service, mapper, client, v1):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        if m.name != 'matmap.service.cli':  # the composition root: loads the tool commands\n"
        "            importlib.import_module(m.name)\n"
        "tools = sorted(m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'skimage')"
        " or m.startswith(('matmap.devkit', 'matmap.export')))\n"
        "assert not tools, f'run time loaded tooling: {tools[:5]}'\n"
        "import matmap.service.cli\n"
        "bad = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "print('TORCH' if bad else 'CLEAN')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().endswith("CLEAN"), "torch was imported at run time"
