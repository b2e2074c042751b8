"""deploy/requirements-runtime.txt: the image's pinned runtime set is complete, torch-free,
satisfies pyproject's runtime requirements, and is what the tested .venv runs."""
from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO_ROOT = Path(__file__).resolve().parents[2]
LOCK = REPO_ROOT / "deploy" / "requirements-runtime.txt"
LOCAL = {"matmap-client"}  # deploy/lock_runtime.py LOCAL: installed from ./client, never pinned
sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "deploy"))
from pip_check import ALLOWED_MISSING as SKIPPED_EDGES  # noqa: E402  (open3d's viewer packages)
PIN = re.compile(r"^([A-Za-z0-9_.\-]+)==([^\s;#]+)$")


def _pins() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        match = PIN.match(line)
        assert match, f"not an exact pin: {line!r}"
        name = canonicalize_name(match.group(1))
        assert name not in pins, f"{name} pinned twice"
        pins[name] = match.group(2)
    return pins


def _runtime_requirements() -> list[Requirement]:
    data = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
    return [Requirement(r) for r in data["project"]["dependencies"]]


def test_lock_pins_every_runtime_requirement_within_its_specifier():
    pins = _pins()
    for req in _runtime_requirements():
        name = canonicalize_name(req.name)
        if name in LOCAL:  # built from this repository (client/), installed before the server
            assert name not in pins, f"{name} is built from the repository; the lock must not pin it"
            continue
        assert name in pins, f"{req.name} (pyproject) is not in the lock"
        assert req.specifier.contains(pins[name], prereleases=True), f"{name}=={pins[name]} violates {req}"


def test_lock_has_no_build_time_packages():
    pins = _pins()
    for banned in ("torch", "torchvision", "onnx", "onnxscript", "pytest", "checkov", "grpcio-tools"):
        assert banned not in pins, f"{banned} must not be in the runtime image"


def test_lock_is_closed_under_the_pinned_packages_requirements():
    """Each locked package's own requirements (markers for this Python) are locked too, in a
    version they accept; so `pip install --no-deps -r` in the Dockerfile is complete."""
    pins = _pins()
    for name, version in pins.items():
        dist = metadata.distribution(name)
        assert dist.version == version, (
            f"{name}: lock {version}, .venv {dist.version}: the image would not run what the tests "
            f"ran; run `.venv/bin/python deploy/lock_runtime.py`")
        for line in dist.requires or []:
            req = Requirement(line)
            if req.marker is not None and not req.marker.evaluate({"extra": ""}):
                continue
            child = canonicalize_name(req.name)
            if child in LOCAL or child in SKIPPED_EDGES.get(canonicalize_name(name), ()):
                continue  # built from this repo / open3d's viewer packages, left out on purpose
            assert child in pins, f"{name} needs {req}, which the lock lacks"
            assert req.specifier.contains(pins[child], prereleases=True), f"{name} needs {req}, lock has {pins[child]}"


def test_lock_is_up_to_date_with_the_generator():
    result = subprocess.run([sys.executable, str(REPO_ROOT / "deploy" / "lock_runtime.py"), "--check"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_runtime_lock_has_no_plotting_or_viewer_packages():
    """The runtime image holds the runtime: no plotting (devkit) and no open3d viewer stack."""
    pins = _pins()
    for name in ("matplotlib", "scikit-image", "plotly", "dash", "flask", "ipywidgets", "torch"):
        assert canonicalize_name(name) not in pins, f"{name} is in the runtime lock"


def test_image_pip_check_accepts_only_the_open3d_viewer_packages():
    from pip_check import unexpected
    report = ("open3d 0.20.0 requires dash, which is not installed.\n"
              "open3d 0.20.0 requires ipywidgets, which is not installed.\n")
    assert unexpected(report) == []
    assert unexpected("No broken requirements found.\n") == []
    other = "onnxruntime 1.32.0 requires flatbuffers, which is not installed."
    assert unexpected(report + other + "\n") == [other]
    clash = "open3d 0.20.0 has requirement numpy>=1.18.0, but you have numpy 1.0."
    assert unexpected(clash) == [clash]
