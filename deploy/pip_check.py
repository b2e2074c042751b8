"""`pip check` for the runtime image: the installed set must be consistent, except for the
open3d viewer requirements the lock leaves out on purpose (deploy/lock_runtime.py,
SKIPPED_EDGES; mapper/open3d_runtime.py imports open3d without them). Exit 1 on anything else.

Usage (image build): python deploy/pip_check.py   (runs the interpreter's own pip)
"""
from __future__ import annotations

import re
import subprocess
import sys

ALLOWED_MISSING = {"open3d": {"dash", "werkzeug", "flask", "nbformat", "configargparse", "ipywidgets"}}
LINE = re.compile(r"^(?P<pkg>\S+) \S+ requires (?P<req>[A-Za-z0-9_.-]+), which is not installed\.$")


def unexpected(report: str) -> list[str]:
    """The lines of a `pip check` report that are not an allowed missing requirement."""
    bad = []
    for line in report.splitlines():
        line = line.strip()
        if not line or line == "No broken requirements found.":
            continue
        m = LINE.match(line)
        norm = (lambda n: re.sub(r"[-_.]+", "-", n).lower())
        if m and norm(m["req"]) in ALLOWED_MISSING.get(norm(m["pkg"]), ()):
            continue
        bad.append(line)
    return bad


def main() -> int:
    done = subprocess.run([sys.executable, "-m", "pip", "check"], capture_output=True, text=True)
    bad = unexpected(done.stdout + done.stderr)
    for line in bad:
        print(line, file=sys.stderr)
    print("pip check: consistent (open3d's viewer requirements left out on purpose)" if not bad
          else f"pip check: {len(bad)} broken requirement(s)")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
