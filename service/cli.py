"""The `matmap` command line.

Each package registers its own commands, so owners do not collide:
  service.commands  -> serve, segment, demo, map, bench service
  export.cli        -> export, bench model        (torch imported inside command bodies)
  export.train_cli  -> train, eval                (torch imported inside command bodies)
  mapper.cli        -> bench map
`matmap serve` must never import torch (tests/test_no_torch.py checks it).
"""
from __future__ import annotations

import typer

app = typer.Typer(
    name="matmap",
    help="Material segmentation and Bayesian 3D material mapping over gRPC.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)
bench_app = typer.Typer(help="Benchmarks; each prints JSON with ratios to the baseline of the same run.",
                        no_args_is_help=True)
app.add_typer(bench_app, name="bench")


def _register_all() -> None:
    from matmap.service import commands
    commands.register(app, bench_app)
    for module_name in ("matmap.export.cli", "matmap.export.train_cli", "matmap.mapper.cli"):
        try:
            module = __import__(module_name, fromlist=["register"])
        except ModuleNotFoundError as exc:  # a package still being written
            if exc.name != module_name:
                raise
            continue
        module.register(app, bench_app)


_register_all()

@app.command()
def demo(
    out: str = typer.Option("out/demo", help="Folder for overlay.png, map.ply, map_view.png, summary.json."),
    frames: int = typer.Option(24, min=2, help="Frames in the synthetic orbit."),
    width: int = typer.Option(640, min=64, help="Frame width in pixels."),
    height: int = typer.Option(480, min=48, help="Frame height in pixels."),
    voxel_size: float = typer.Option(0.02, min=0.005, help="Voxel edge in metres."),
    seed: int = typer.Option(0, help="Scene seed."),
    server: str = typer.Option(None, help="Use a running server (host:port) instead of starting one."),
    model_dir: str = typer.Option(None, help="Model folder (default: the embedded deploy/models/default)."),
) -> None:
    """The main job end to end: server, synthetic RGB-D sequence, mapping, region answers."""
    from pathlib import Path

    from matmap.service.demo import run_demo

    run_demo(Path(out), frames=frames, width=width, height=height, voxel_size_m=voxel_size, seed=seed,
             server=server, model_dir=Path(model_dir) if model_dir else None)


BENCHES = ("model", "map", "service")


@bench_app.command("all")
def bench_all(
    json_output: bool = typer.Option(True, "--json/--no-json", help="Print the combined JSON."),
    out: str = typer.Option("out/bench", help="Folder for one JSON file per benchmark."),
    quick: bool = typer.Option(False, help="Fewer repeats (smoke run)."),
) -> None:
    """Run every benchmark in turn (`bench model`, `bench map`, `bench service`).

    Each runs in its own process so that one's threads and memory do not disturb the next;
    each prints ratios against the baseline it measured in the same run.
    """
    import json
    import subprocess
    import sys
    from pathlib import Path

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    combined: dict[str, object] = {}
    failed = []
    for name in BENCHES:
        cmd = [sys.executable, "-m", "matmap.service.cli", "bench", name, "--json"]
        if quick:
            cmd.append("--quick")
        typer.echo(f"== matmap bench {name}", err=True)
        result = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
        text = result.stdout.strip()
        try:
            combined[name] = json.loads(text[text.index("{"):]) if "{" in text else {}
        except json.JSONDecodeError:
            combined[name] = {"error": "output was not JSON", "stdout_tail": text[-2000:]}
        if result.returncode != 0:
            failed.append(name)
            combined[name] = {"error": f"exit code {result.returncode}", "result": combined[name]}
        (out_dir / f"{name}.json").write_text(json.dumps(combined[name], indent=2) + "\n")
    (out_dir / "all.json").write_text(json.dumps(combined, indent=2) + "\n")
    if json_output:
        typer.echo(json.dumps(combined, indent=2))
    if failed:
        raise typer.Exit(code=1)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
