"""docs/cli.md's ten common CLI mistakes, run as written: stderr is exactly the documented line
(one line, no traceback) and the exit code is the documented one; an unreachable --server fails
in seconds."""
from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from svc_fixtures import tiny_model_dir  # noqa: F401 (fixture)
from svc_helpers import make_settings, start_server

DOC = Path(__file__).resolve().parents[2] / "docs" / "cli.md"
TOKEN = "right-token"


def _cell_code(cell: str) -> str:
    cell = cell.strip()
    if cell.startswith("`` ") and cell.endswith(" ``"):
        return cell[3:-3]
    assert cell.startswith("`") and cell.endswith("`"), cell
    return cell[1:-1]


def documented_mistakes() -> list[tuple[int, str, str, int]]:
    rows = []
    section = DOC.read_text().split("## Ten common mistakes", 1)[1]
    for line in section.splitlines():
        if not re.match(r"^\|\s*\d+\s*\|", line):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        number, _mistake, command, output, code = cells
        rows.append((int(number), _cell_code(command), _cell_code(output), int(code)))
    return rows


def test_the_doc_lists_ten_mistakes_with_distinct_kinds():
    rows = documented_mistakes()
    assert [r[0] for r in rows] == list(range(1, 11))
    assert len({r[3] for r in rows}) >= 6  # usage, input, model, connect, auth, port


@pytest.fixture(scope="module")
def places(tmp_path_factory, tiny_model_dir):  # noqa: F811
    root = tmp_path_factory.mktemp("mistakes")
    (root / "empty").mkdir()
    seq = root / "seq"
    (seq / "color").mkdir(parents=True)
    (seq / "depth").mkdir()
    for i in range(2):
        cv2.imwrite(str(seq / "color" / f"{i:06d}.png"), np.full((48, 64, 3), 120, np.uint8))
        cv2.imwrite(str(seq / "depth" / f"{i:06d}.png"), np.full((48, 64), 1500, np.uint16))
    (seq / "camera.json").write_text('{"width": 64, "height": 48, "intrinsic_matrix": [60, 0, 0, 0, 60, 0, 31.5, 23.5, 1]}')
    (root / "notes.png").write_text("not an image\n")
    cv2.imwrite(str(root / "image.png"), np.full((48, 64, 3), 90, np.uint8))
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    server, port = start_server(make_settings(tiny_model_dir, root / "snap", auth_token=TOKEN))
    assert server.wait_ready(30), server.state.load_error
    yield {"empty": str(root / "empty"), "seq": str(seq), "notimage": str(root / "notes.png"),
           "image": str(root / "image.png"), "model": str(tiny_model_dir), "busy": str(busy.getsockname()[1]),
           "server": f"127.0.0.1:{port}"}
    server.stop()
    busy.close()


@pytest.mark.parametrize("row", documented_mistakes(), ids=lambda r: f"mistake{r[0]}")
def test_documented_mistake(row, places, tmp_path):
    number, command, expected, code = row
    argv = command.format(**places).split()
    assert argv[0] == "matmap"
    t0 = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "matmap.service.cli", *argv[1:]], capture_output=True,
                            text=True, timeout=120, cwd=tmp_path)
    took = time.monotonic() - t0
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    # the error is the last line; `serve` logs before it (JSON records, gRPC core's own lines)
    assert lines and lines[-1] == expected.format(**places), result.stderr[-3000:]
    for line in lines[:-1]:
        assert argv[1] == "serve" and (line.startswith('{"ts"') or re.match(r"[EWI]\d{4} ", line)), line
    assert result.returncode == code, (result.returncode, result.stderr[-2000:])
    assert "Traceback" not in result.stderr + result.stdout
    if "--server 127.0.0.1:1" in command:
        assert took < 30, f"an unreachable server took {took:.1f} s to report"  # was 120 s


def _cli(*args: str, **env: str) -> subprocess.CompletedProcess:
    import os
    return subprocess.run([sys.executable, "-m", "matmap.service.cli", *args], capture_output=True, text=True,
                          timeout=120, env={**os.environ, **env})


def test_version():
    from matmap import __version__
    result = _cli("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"matmap {__version__}"


@pytest.mark.parametrize("command", ["serve", "map", "segment"])
def test_help_never_cuts_option_names(command):
    """Off a terminal (and at COLUMNS=80) rich drew 80 columns and cut `--max-concurrent-re…`."""
    from matmap.service.cli import app
    from typer.main import get_command

    result = _cli(command, "--help", COLUMNS="80")
    assert result.returncode == 0, result.stderr
    names = [o for p in get_command(app).commands[command].params for o in p.opts if o.startswith("--")]
    assert len(names) >= 5
    for name in names:
        assert re.search(re.escape(name) + r"(?![\w-])", result.stdout), f"{name} cut or missing"
    assert "…" not in "".join(line.split("│")[1][:45] for line in result.stdout.splitlines() if line.count("│") >= 2)
