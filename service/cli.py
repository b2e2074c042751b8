"""The `matmap` command line: every command is registered here, in one place.

  matmap.service.commands   -> serve                                   (runtime, always)
  matmap.devkit.commands    -> demo, segment, map, bench service|map|all (devkit extra)
  matmap.export.cli         -> export, bench model    (train extra; torch inside the bodies)
  matmap.export.train_cli   -> train, eval            (train extra; torch inside the bodies)

The optional groups are plain imports guarded by ImportError, so a runtime-only install (the
image) offers `serve` alone; tests/test_import_graph.py allows these guarded imports here
and nowhere else in the runtime packages. `matmap serve` never imports torch.
"""
from __future__ import annotations

import typer

from matmap.service import cli_errors
from matmap.service import commands as service_commands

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

service_commands.register(app, bench_app)

try:  # the devkit extra (matplotlib and friends) is absent from the runtime image
    from matmap.devkit import commands as devkit_commands
except ModuleNotFoundError as exc:
    if exc.name not in ("matplotlib", "matmap.devkit"):  # a real bug, not a missing extra
        raise
    devkit_commands = None
else:
    devkit_commands.register(app, bench_app)

try:  # the export package: absent where only the runtime is installed
    from matmap.export import cli as export_cli
    from matmap.export import train_cli as export_train_cli
except ModuleNotFoundError as exc:
    if exc.name != "matmap.export":
        raise
    export_cli = export_train_cli = None
else:
    export_cli.register(app, bench_app)
    export_train_cli.register(app, bench_app)


cli_errors.add_version_option(app)


def main() -> None:
    cli_errors.run(app)  # known mistakes: one line and a distinct exit code (service/cli_errors.py)


if __name__ == "__main__":
    main()
