"""Replay a Dockerfile's build steps on the host, under a scratch root, without Docker.

There is no Docker engine in CI, so tests/deploy/test_image_install.py proves the image with
this: every absolute image path the Dockerfile uses (/opt/matmap, /src, /var/lib/matmap, /tmp)
is mapped under a temporary directory, and the builder stage's WORKDIR/ENV/ARG/COPY/RUN lines
run as written (RUN through /bin/sh -c, like Docker; BuildKit `--mount=` flags dropped). The
runtime stage's COPY/ENV/WORKDIR/VOLUME are replayed too; its RUN lines are system set-up
(apt-get, useradd, chown) that would change the host, so they are returned, not run; the
apt package list is checked separately against the shared libraries the wheels need.
"""
from __future__ import annotations

import fnmatch
import json
import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

IMAGE_ROOTS = ("/opt/matmap", "/opt/python", "/src", "/var/lib/matmap", "/tmp")


@dataclass
class Instruction:
    keyword: str      # upper case: FROM, RUN, COPY, ...
    args: str         # the rest, continuation lines joined
    line: int         # 1-based line of the keyword


@dataclass
class Stage:
    name: str
    base: str
    instructions: list[Instruction] = field(default_factory=list)


def parse(path: Path) -> tuple[dict[str, str], list[Stage]]:
    """(global ARG defaults, stages) of a Dockerfile; comments and blank lines dropped."""
    global_args: dict[str, str] = {}
    stages: list[Stage] = []
    pending = ""
    start = 0
    for number, raw in enumerate(path.read_text().splitlines(), start=1):
        stripped = raw.strip()
        if not pending and (not stripped or stripped.startswith("#")):
            continue
        if pending and stripped.startswith("#"):
            continue  # Docker drops comment lines inside a continued instruction
        if not pending:
            start = number
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        text = pending + stripped
        pending = ""
        keyword, _, args = text.partition(" ")
        inst = Instruction(keyword.upper(), args.strip(), start)
        if inst.keyword == "FROM":
            parts = inst.args.split()
            name = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else str(len(stages))
            stages.append(Stage(name, parts[0]))
        elif not stages:
            if inst.keyword == "ARG":
                key, _, value = inst.args.partition("=")
                global_args[key] = value
        else:
            stages[-1].instructions.append(inst)
    return global_args, stages


def map_paths(text: str, root: Path) -> str:
    """Rewrite the image's absolute paths in `text` to live under `root`."""
    # One pass, so a mapped path (itself often under /tmp) is never mapped again.
    alternation = "|".join(re.escape(p) for p in IMAGE_ROOTS)
    return re.sub(rf"(?<![\w./-])({alternation})(?=/|\b|$)", lambda m: str(root) + m.group(1), text)


def _expand(text: str, env: dict[str, str]) -> str:
    return re.sub(r"\$\{(\w+)\}|\$(\w+)", lambda m: env.get(m.group(1) or m.group(2), ""), text)


def _env_pairs(args: str) -> list[tuple[str, str]]:
    tokens = shlex.split(args)
    if tokens and "=" not in tokens[0]:  # legacy `ENV KEY value`
        return [(tokens[0], " ".join(tokens[1:]))]
    return [tuple(token.split("=", 1)) for token in tokens]  # type: ignore[misc]


def dockerignore_allows(ignore_file: Path, relpath: str) -> bool:
    """Whether BuildKit would send `relpath` (repo-relative) with this ignore file."""
    allowed = True
    for line in ignore_file.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pattern = line[1:] if negate else line
        pattern = pattern.rstrip("/")
        parts = relpath.split("/")
        prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
        hit = any(fnmatch.fnmatch(p, pattern) or fnmatch.fnmatch(p, pattern.replace("**/", ""))
                  for p in prefixes)
        if hit:
            allowed = negate
    return allowed


def _copy(src: Path, dst: Path) -> None:
    if src.is_dir():
        shutil.copytree(src, dst, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    else:
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)


@dataclass
class Replay:
    """State of the replayed build: env and working directory per stage, skipped RUN lines."""

    root: Path
    context: Path
    base_path: str                      # PATH of the "base image" (where `python` is found)
    extra_env: dict[str, str] = field(default_factory=dict)  # e.g. a local wheel mirror for pip
    env: dict[str, str] = field(default_factory=dict)
    cwd: Path | None = None
    skipped_runs: list[str] = field(default_factory=list)
    entrypoint: list[str] = field(default_factory=list)
    healthcheck: list[str] = field(default_factory=list)
    volumes: list[str] = field(default_factory=list)
    log: list[str] = field(default_factory=list)

    def stage_env(self) -> dict[str, str]:
        return {"PATH": self.base_path, "HOME": str(self.root / "root"), "LANG": "C.UTF-8",
                **self.extra_env}

    def run_stage(self, stage: Stage, global_args: dict[str, str], *, execute_runs: bool,
                  ignore_file: Path | None = None, timeout_s: float = 1800) -> None:
        self.env = self.stage_env() | {k: v for k, v in global_args.items()}
        self.cwd = self.root
        for sub in ("root", "tmp"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        for inst in stage.instructions:
            kw, args = inst.keyword, inst.args
            if kw == "ARG":
                key, _, value = args.partition("=")
                self.env.setdefault(key, _expand(value, self.env))
            elif kw == "ENV":
                for key, value in _env_pairs(args):
                    self.env[key] = map_paths(_expand(value, self.env), self.root)
            elif kw == "WORKDIR":
                target = map_paths(_expand(args, self.env), self.root)
                self.cwd = Path(target) if Path(target).is_absolute() else self.cwd / target
                self.cwd.mkdir(parents=True, exist_ok=True)
            elif kw == "COPY":
                self._copy_instruction(args, ignore_file)
            elif kw == "RUN":
                command = re.sub(r"^(--\S+\s+)+", "", args)
                if not execute_runs:
                    self.skipped_runs.append(command)
                    continue
                command = map_paths(command, self.root)
                self.log.append(f"RUN {command}")
                subprocess.run(["/bin/sh", "-c", command], cwd=self.cwd, env=self.env,
                               check=True, timeout=timeout_s)
            elif kw == "VOLUME":
                for volume in re.findall(r'"([^"]+)"', args) or args.split():
                    self.volumes.append(volume)
                    Path(map_paths(volume, self.root)).mkdir(parents=True, exist_ok=True)
            elif kw == "ENTRYPOINT":
                self.entrypoint = _json_list(args)
            elif kw == "HEALTHCHECK":
                _, _, cmd = args.partition("CMD")
                self.healthcheck = [map_paths(a, self.root) for a in _json_list(cmd.strip())]

    def _copy_instruction(self, args: str, ignore_file: Path | None) -> None:
        tokens = shlex.split(args)
        from_stage = None
        while tokens and tokens[0].startswith("--"):
            flag = tokens.pop(0)
            if flag.startswith("--from="):
                from_stage = flag.split("=", 1)[1]
        *sources, dest = tokens
        dest_path = Path(map_paths(dest, self.root))
        if not dest_path.is_absolute():
            dest_path = self.cwd / dest
        for source in sources:
            if from_stage is not None:  # same mapped root for every stage: already in place
                src = Path(map_paths(source, self.root))
                if src.resolve() != dest_path.resolve():
                    _copy(src, dest_path)
                continue
            if ignore_file is not None and not dockerignore_allows(ignore_file, source.rstrip("/")):
                raise AssertionError(f"COPY {source}: excluded by {ignore_file.name}")
            src = self.context / source
            if not src.exists():
                raise FileNotFoundError(f"COPY {source}: not in the build context")
            target = dest_path / src.name if (dest.endswith("/") or len(sources) > 1) and src.is_file() else dest_path
            _copy(src, target)
            self.log.append(f"COPY {source} -> {target}")


def _json_list(text: str) -> list[str]:
    return list(json.loads(text))
