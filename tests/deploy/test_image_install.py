"""The runtime image without Docker: replay deploy/Dockerfile in a fresh venv and serve from it.

No Docker engine runs in CI, so the builder stage's own COPY and RUN lines (the same
requirements file, the same pip commands) are replayed by tests/deploy/dockerfile_replay.py
under a scratch root; the runtime stage's ENV/WORKDIR/ENTRYPOINT/HEALTHCHECK are then used
to start `matmap serve` from that venv with the shipped default model. This proves the
image's dependency set has no torch and is enough to serve grpc.health.v1 and Segment.
The runtime stage's apt packages are checked against the shared libraries the locked wheels
load (ldd + dpkg), the part of the image a venv cannot reproduce.

The install is heavy (open3d ~400 MB, onnxruntime, opencv): marked `slow`, run once per
session. Wheels are mirrored once into a wheelhouse (MATMAP_DEPLOY_WHEELHOUSE, default
~/.cache/matmap/deploy-wheels) with `pip download` and the replayed `pip install` reads them
with PIP_FIND_LINKS/PIP_NO_INDEX, as BuildKit's pip cache mount does for the image build.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import dockerfile_replay as replay

REPO_ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = REPO_ROOT / "deploy" / "Dockerfile"
LOCK = REPO_ROOT / "deploy" / "requirements-runtime.txt"
MODEL_DIR = REPO_ROOT / "deploy" / "models" / "default"
WHEELHOUSE = Path(os.environ.get("MATMAP_DEPLOY_WHEELHOUSE",
                                 Path.home() / ".cache" / "matmap" / "deploy-wheels"))
SERVE_TIMEOUT_S = 300.0


def _base_python_dir() -> str:
    """Directory of the interpreter the .venv was made from: the image's `python`."""
    return str(Path(getattr(sys, "_base_executable", sys.executable)).resolve().parent)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _tail(path: Path, chars: int = 4000) -> str:
    return path.read_text(errors="replace")[-chars:] if path.exists() else "(no log)"


def _wheelhouse_complete() -> bool:
    """Whether WHEELHOUSE holds a wheel of every pinned name==version of the lock."""
    have = set()
    for wheel in WHEELHOUSE.glob("*.whl"):
        name, version = wheel.name.split("-")[:2]
        have.add((re.sub(r"[-_.]+", "_", name).lower(), version))
    for line in LOCK.read_text().splitlines():
        if "==" in line and not line.lstrip().startswith("#"):
            name, version = line.strip().split("==")
            if (re.sub(r"[-_.]+", "_", name).lower(), version) not in have:
                return False
    return True


@pytest.fixture(scope="session")
def image(tmp_path_factory) -> replay.Replay:
    """The replayed image: builder stage run, runtime stage's ENV/COPY applied."""
    global_args, stages = replay.parse(DOCKERFILE)
    builder, runtime = stages[0], stages[-1]
    assert (builder.name, runtime.name) == ("builder", "runtime")
    assert builder.base == runtime.base == "python:3.11-slim-bookworm"
    assert sys.version_info[:2] == (3, 11), "the image runs CPython 3.11; so must this test"
    WHEELHOUSE.mkdir(parents=True, exist_ok=True)
    if not _wheelhouse_complete():  # a full mirror needs no index (works offline)
        log = tmp_path_factory.mktemp("logs") / "pip-download.log"
        with log.open("w") as out:
            result = subprocess.run(
                [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:",
                 "--progress-bar", "off", "-r", str(LOCK), "-d", str(WHEELHOUSE)],
                stdout=out, stderr=subprocess.STDOUT, timeout=1800)
        assert result.returncode == 0, f"pip download failed:\n{_tail(log)}"
    root = tmp_path_factory.mktemp("image")
    state = replay.Replay(root=root, context=REPO_ROOT,
                          base_path=f"{_base_python_dir()}:/usr/local/bin:/usr/bin:/bin",
                          extra_env={"PIP_FIND_LINKS": str(WHEELHOUSE), "PIP_NO_INDEX": "1",
                                     "PIP_DISABLE_PIP_VERSION_CHECK": "1"})
    ignore = DOCKERFILE.with_name("Dockerfile.dockerignore")
    state.run_stage(builder, global_args, execute_runs=True, ignore_file=ignore)
    state.run_stage(runtime, global_args, execute_runs=False, ignore_file=ignore)
    return state


def _venv(image: replay.Replay) -> Path:
    return image.root / "opt" / "matmap" / "venv"


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_fresh_venv_has_the_locked_set_and_no_torch(image):
    python = _venv(image) / "bin" / "python"
    result = subprocess.run([str(python), "-c", "import torch"], capture_output=True, text=True,
                            env=image.env, cwd=image.cwd)
    assert result.returncode != 0 and "No module named 'torch'" in result.stderr
    listing = subprocess.run([str(python), "-m", "pip", "list", "--format=json"], capture_output=True,
                             text=True, env=image.env, cwd=image.cwd, check=True)
    installed = {re.sub(r"[-_.]+", "-", p["name"]).lower(): p["version"] for p in json.loads(listing.stdout)}
    locked = {}
    for line in LOCK.read_text().splitlines():
        if "==" in line and not line.lstrip().startswith("#"):
            name, version = line.strip().split("==")
            locked[re.sub(r"[-_.]+", "-", name).lower()] = version
    assert set(installed) - set(locked) == {"matmap", "matmap-client", "pip"}
    assert {k: installed[k] for k in locked} == locked
    # matmap came from the wheel built in the image, not from the repository checkout.
    where = subprocess.run([str(python), "-c", "from matmap import service, mapper, v1; print(service.__file__)"],
                           capture_output=True, text=True, env=image.env, cwd=image.cwd)
    assert where.returncode == 0, where.stderr
    assert where.stdout.strip().startswith(str(_venv(image))), where.stdout
    # the image holds run time only: `matmap` offers serve, no tool command (no devkit extra there)
    cli = subprocess.run([str(_venv(image) / "bin" / "matmap"), "--help"], capture_output=True, text=True,
                         env=image.env | {"COLUMNS": "200"}, cwd=image.cwd, timeout=120)
    assert cli.returncode == 0, cli.stderr
    commands = {line.strip("│ ").split()[0] for line in cli.stdout.splitlines() if line.startswith("│ ") and
                line.strip("│ ")[:1].isalpha()}
    assert "serve" in commands and not commands & {"demo", "segment", "map"}, cli.stdout
    tools = subprocess.run([str(python), "-c", "import matplotlib"], capture_output=True, text=True,
                           env=image.env, cwd=image.cwd)
    assert tools.returncode != 0 and "No module named 'matplotlib'" in tools.stderr


def _read_only_tree(image: replay.Replay) -> dict[str, tuple[int, int]]:
    """(size, mtime_ns) of every file of the replayed image outside its writable mounts."""
    writable = [image.root / "tmp", image.root / "var" / "lib" / "matmap" / "snapshots", image.root / "root"]
    tree = {}
    for path in image.root.rglob("*"):
        if path.is_file() and not any(path.is_relative_to(w) for w in writable):
            stat = path.stat()
            tree[str(path.relative_to(image.root))] = (stat.st_size, stat.st_mtime_ns)
    return tree


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_server_from_fresh_venv_serves_health_and_segment(image, tmp_path):
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from matmap.v1 import mapping_pb2, mapping_pb2_grpc, segmentation_pb2, segmentation_pb2_grpc, types_pb2

    if not (MODEL_DIR / "segmenter.onnx").is_file():
        pytest.skip(f"the shipped default model {MODEL_DIR}/segmenter.onnx is not there yet")
    model_in_image = Path(image.env["MATMAP_MODEL_DIR"])
    assert model_in_image.is_relative_to(image.root) and (model_in_image / "segmenter.onnx").is_file()
    assert image.entrypoint == ["matmap", "serve"]
    exe = shutil.which(image.entrypoint[0], path=image.env["PATH"])
    assert exe and Path(exe).is_relative_to(_venv(image)), exe
    port, metrics_port = _free_port(), _free_port()
    env = image.env | {"MATMAP_HOST": "127.0.0.1", "MATMAP_PORT": str(port),
                       "MATMAP_METRICS_HOST": "127.0.0.1", "MATMAP_METRICS_PORT": str(metrics_port),
                       "MATMAP_INTRA_OP_THREADS": "2", "MATMAP_DRAIN_GRACE_S": "2"}
    health_cmd = [shutil.which(image.healthcheck[0], path=env["PATH"]), *image.healthcheck[1:]]

    # The image's HEALTHCHECK reports failure while nothing listens.
    down = subprocess.run(health_cmd, capture_output=True, text=True, env=env, cwd=image.cwd, timeout=60)
    assert down.returncode == 1, down.stdout + down.stderr

    before = _read_only_tree(image)
    log = tmp_path / "serve.log"
    with log.open("w") as out:
        proc = subprocess.Popen([exe, *image.entrypoint[1:]], stdout=out, stderr=subprocess.STDOUT,
                                env=env, cwd=image.cwd)
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    try:
        health = health_pb2_grpc.HealthStub(channel)
        deadline = time.monotonic() + SERVE_TIMEOUT_S
        status = None
        while time.monotonic() < deadline:
            assert proc.poll() is None, f"matmap serve exited with {proc.returncode}:\n{_tail(log)}"
            try:
                status = health.Check(health_pb2.HealthCheckRequest(), timeout=2).status
                if status == health_pb2.HealthCheckResponse.SERVING:
                    break
            except grpc.RpcError:
                pass
            time.sleep(1.0)
        assert status == health_pb2.HealthCheckResponse.SERVING, f"not SERVING after {SERVE_TIMEOUT_S}s:\n{_tail(log)}"

        up = subprocess.run(health_cmd, capture_output=True, text=True, env=env, cwd=image.cwd, timeout=60)
        assert up.returncode == 0 and "SERVING" in up.stdout, up.stdout + up.stderr

        height, width = 72, 96
        rgb = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
        request = segmentation_pb2.SegmentRequest(
            image=types_pb2.Image(width=width, height=height, encoding=types_pb2.ENCODING_RGB8, data=rgb.tobytes()),
            options=segmentation_pb2.SegmentOptions(working_width=128, working_height=128),
            sequence=7)
        reply = segmentation_pb2_grpc.SegmentationStub(channel).Segment(request, timeout=120)
        assert reply.sequence == 7 and reply.num_classes == 23
        assert (reply.labels.width, reply.labels.height) == (width, height)
        labels = np.frombuffer(reply.labels.data, np.uint8)
        assert labels.size == width * height and labels.max() < reply.num_classes
        assert len(reply.class_fractions) == 23 and abs(sum(reply.class_fractions) - 1.0) < 1e-3

        with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10) as response:
            body = response.read().decode()
        assert response.status == 200 and "matmap" in body

        # A live session is snapshotted into the image's snapshot VOLUME on SIGTERM.
        snapshot_dir = Path(image.env["MATMAP_SNAPSHOT_DIR"])
        assert snapshot_dir.is_relative_to(image.root) and snapshot_dir.name == "snapshots"
        session_id = "0123456789abcdef0123456789abcdef"
        config = mapping_pb2.SessionConfig(
            intrinsics=types_pb2.CameraIntrinsics(width=96, height=72, fx=80.0, fy=80.0, cx=48.0, cy=36.0),
            voxel_size_m=0.05)
        info = mapping_pb2_grpc.MappingStub(channel).CreateSession(
            mapping_pb2.CreateSessionRequest(config=config, session_id=session_id),
            metadata=(("x-matmap-session", session_id),), timeout=30)
        assert info.session_id == session_id

        proc.send_signal(signal.SIGTERM)
        returncode = proc.wait(timeout=60)
        assert returncode == 0, f"SIGTERM exit {returncode}:\n{_tail(log)}"
        files = {p.name: json.loads(p.read_text()) for p in snapshot_dir.glob("*.json")}
        metas = [m for m in files.values() if "snapshot_id" in m]
        assert [m["session_id"] for m in metas] == [session_id], f"snapshots: {files}\n{_tail(log)}"
        assert (snapshot_dir / f'{metas[0]["snapshot_id"]}.map').stat().st_size == metas[0]["bytes"]
        # Read-only-friendly: the server wrote nothing outside /tmp and the snapshot volume.
        assert _read_only_tree(image) == before
    finally:
        channel.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ------------------------------------------------------------------ shared libraries (apt)
OPTIONAL_FRAMEWORK_LIB = re.compile(r"lib(tensorflow|torch|c10)")
# numba's TBB threading layer (tbbpool*.so) loads only when the optional `tbb` wheel is
# installed; without it numba uses its OpenMP layer (omppool: libgomp1, installed) or workqueue
OPTIONAL_EXTENSION = re.compile(r"^tbbpool\.")


def _runtime_apt_packages() -> list[str]:
    _, stages = replay.parse(DOCKERFILE)
    packages = []
    for inst in stages[-1].instructions:
        if inst.keyword == "RUN" and "apt-get install" in inst.args:
            after = inst.args.split("apt-get install", 1)[1].split("&&", 1)[0]
            # "name=version" pins (hadolint DL3008): the package name is before the "="
            packages += [t.strip("'\"").split("=", 1)[0] for t in after.split() if not t.startswith("-")]
    return packages


def _apt_closure(roots: set[str]) -> set[str]:
    """roots plus everything they Depend/Pre-Depend on, alternatives included (a superset of
    what apt installs), from one `apt-cache depends --recurse` over the host's package lists."""
    out = subprocess.run(["apt-cache", "depends", "--recurse", "--no-recommends", "--no-suggests",
                          "--no-conflicts", "--no-breaks", "--no-replaces", "--no-enhances", *sorted(roots)],
                         capture_output=True, text=True, check=True).stdout
    return {line.split(":")[0] for line in out.splitlines() if line and not line[0].isspace()
            and not line.startswith("<")} | roots


def test_runtime_apt_packages_provide_every_shared_library_the_wheels_load():
    """Every system library that a locked wheel's extension modules link (ldd) belongs to a
    Debian package the runtime stage installs, or to the slim base (Priority: required)."""
    if not (shutil.which("ldd") and shutil.which("dpkg") and shutil.which("apt-cache")):
        pytest.skip("needs ldd, dpkg and apt-cache (a Debian/Ubuntu host)")
    os_release = Path("/etc/os-release").read_text()
    if "bookworm" not in os_release:
        pytest.skip("package names are checked on Debian bookworm, the image's base")
    from importlib import metadata

    locked = [line.split("==")[0] for line in LOCK.read_text().splitlines()
              if "==" in line and not line.lstrip().startswith("#")]
    libraries: set[str] = set()
    for name in locked:
        dist = metadata.distribution(name)
        vendored = {file.name for file in dist.files or []}
        objects = [str(dist.locate_file(f)) for f in dist.files or [] if re.search(r"\.so(\.\d+)*$", f.name)]
        if not objects:
            continue
        # one ldd call per distribution; with several files it prints a "path:" header for each
        out = subprocess.run(["ldd", *objects], capture_output=True, text=True).stdout
        sections = re.split(r"^(\S.*):\n", out if len(objects) > 1 else f"{objects[0]}:\n{out}", flags=re.M)[1:]
        for path, body in zip(sections[::2], sections[1::2]):
            links = re.findall(r"^\s*(\S+) => (\S+)", body, re.M)
            if any(OPTIONAL_FRAMEWORK_LIB.match(lib) for lib, _ in links):
                continue  # open3d's optional TF/PyTorch ops, loaded only by open3d.ml.*
            if OPTIONAL_EXTENSION.match(Path(path).name):
                continue
            for lib, resolved in links:
                if resolved == "not" and lib in vendored:
                    continue  # auditwheel-vendored sibling, found through the loader's RPATH
                assert resolved != "not", f"{Path(path).name}: {lib} not found on this host"
                if "site-packages" not in resolved:
                    libraries.add(os.path.realpath(resolved))
    assert libraries, "found no shared libraries: ldd did not run?"
    owners: dict[str, str] = {}
    for lib in sorted(libraries):
        # usrmerge: /lib/... may be registered as /usr/lib/... or the other way round
        alt = lib.replace("/usr/lib/", "/lib/", 1) if lib.startswith("/usr/lib/") else "/usr" + lib
        out = subprocess.run(["dpkg", "-S", lib, alt], capture_output=True, text=True).stdout
        assert out, f"no Debian package owns {lib}"
        owners[lib] = out.split(":")[0].strip()
    required = subprocess.run(["dpkg-query", "-W", "-f", "${Package} ${Priority}\n"],
                              capture_output=True, text=True, check=True).stdout
    base = {line.split()[0] for line in required.splitlines() if line.endswith(" required")}
    apt = set(_runtime_apt_packages())
    assert {"libusb-1.0-0", "libgomp1"} <= apt
    provided = _apt_closure(apt | base)
    missing = {lib: pkg for lib, pkg in owners.items() if pkg not in provided}
    assert not missing, f"runtime image lacks the packages of: {missing}"
