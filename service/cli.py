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
    from service import commands
    commands.register(app, bench_app)
    for module_name in ("export.cli", "export.train_cli", "mapper.cli"):
        try:
            module = __import__(module_name, fromlist=["register"])
        except ModuleNotFoundError as exc:  # a package still being written
            if exc.name != module_name:
                raise
            continue
        module.register(app, bench_app)


_register_all()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
