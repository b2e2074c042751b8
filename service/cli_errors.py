"""How the `matmap` command line ends on a known mistake: one line on stderr, `matmap: error: ...`,
and an exit code per kind of mistake (docs/cli.md lists ten common ones). Anything not
recognised here is a bug and keeps its traceback.

  1 unexpected error (a bug: traceback)      5 cannot reach the server / connection timed out
  2 usage: unknown option, bad value         6 the server refused the request (its gRPC status)
  3 input: a file or folder missing/unusable 7 not authorised (token / client certificate)
  4 model: no model folder, model unusable   8 cannot listen: the port is in use

Also here: the help tables' width (option names are never cut) and the connect timeout that
turns an unreachable --server into one line within seconds.
"""
from __future__ import annotations

import errno
import os
import shutil
import sys
from typing import Callable, Optional

USAGE, INPUT, MODEL, CONNECT, SERVER, AUTH, PORT = 2, 3, 4, 5, 6, 7, 8
CONNECT_TIMEOUT_S = 5.0
HELP_MIN_WIDTH = 130  # the longest option rows (serve's) fit unbroken


class CliError(Exception):
    """A mistake the user can fix: `message` is the whole story, `code` its kind."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.message, self.code = message, code


def _grpc_error(exc) -> Optional[CliError]:
    import grpc

    code, details = exc.code(), (exc.details() or "").strip()
    if code == grpc.StatusCode.UNAVAILABLE:
        return CliError(f"cannot reach the matmap server: {details or 'unavailable'}", CONNECT)
    if code == grpc.StatusCode.DEADLINE_EXCEEDED:
        return CliError(f"the matmap server did not answer in time: {details or 'deadline exceeded'}", CONNECT)
    if code in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
        return CliError(f"not authorised by the server ({code.name}): {details} (check --token / MATMAP_TOKEN)", AUTH)
    return CliError(f"the server refused the request ({code.name}): {details}", SERVER)


def classify(exc: BaseException) -> Optional[CliError]:
    """The CliError a known mistake amounts to, or None for a bug."""
    if isinstance(exc, CliError):
        return exc
    try:
        import grpc
        if isinstance(exc, grpc.RpcError) and hasattr(exc, "code"):
            return _grpc_error(exc)
        if isinstance(exc, grpc.FutureTimeoutError):
            return CliError("connection to the matmap server timed out", CONNECT)
    except ImportError:  # pragma: no cover - grpc is a runtime dependency
        pass
    if isinstance(exc, RuntimeError) and "Failed to bind to address" in str(exc):
        address = str(exc).split("address", 1)[1].split(";", 1)[0].strip()
        return CliError(f"cannot listen on {address}: the port is in use (choose another with --port)", PORT)
    if isinstance(exc, OSError) and exc.errno == errno.EADDRINUSE:
        return CliError(f"cannot listen: {exc.strerror} (choose another port)", PORT)
    from matmap.service.inference import ModelError  # runtime module, imports no torch
    if isinstance(exc, ModelError):
        return CliError(f"the model cannot be used: {exc}", MODEL)
    if isinstance(exc, (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)):
        name = exc.filename or exc
        return CliError(f"{name}: {exc.strerror or exc}", INPUT)
    return None


def require_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """Fail within `timeout_s` when nothing accepts connections at `address` (instead of the
    client's 120 s wait for SERVING, meant for a server that is still loading)."""
    import socket

    import grpc

    host, _, port = address.rpartition(":")
    if host and port.isdigit() and not address.startswith(("unix:", "dns:", "ipv4:", "ipv6:")):
        try:  # a refused TCP connect is known at once; gRPC's channel would retry until the timeout
            socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
        except ConnectionRefusedError:
            raise CliError(f"cannot reach a matmap server at {address}: connection refused "
                           f"(is it running? check --server)", CONNECT) from None
        except OSError as exc:
            raise CliError(f"cannot reach a matmap server at {address}: {exc.strerror or exc} "
                           f"(check --server)", CONNECT) from None
    channel = grpc.insecure_channel(address)
    try:
        grpc.channel_ready_future(channel).result(timeout=timeout_s)
    except grpc.FutureTimeoutError:
        raise CliError(f"cannot reach a matmap server at {address} within {timeout_s:g} s "
                       f"(is it running? check --server)", CONNECT) from None
    finally:
        channel.close()


def wide_help() -> None:
    """Help tables at least HELP_MIN_WIDTH wide (rich's default off a terminal is 80, which cut
    `--max-concurrent-re…`); TERMINAL_WIDTH still wins when set."""
    if os.environ.get("TERMINAL_WIDTH"):
        return
    import typer.rich_utils

    typer.rich_utils.MAX_WIDTH = max(shutil.get_terminal_size((HELP_MIN_WIDTH, 24)).columns, HELP_MIN_WIDTH)


def _fail(message: str, code: int) -> None:
    print(f"matmap: error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(code)


def run(app: Callable[..., object]) -> None:
    """Run the typer app; a known mistake ends as one line and its exit code. Click's usage
    errors too (typer would draw a usage line, a hint and a boxed message)."""
    import typer
    from typer import _click

    wide_help()
    try:
        rv = app(standalone_mode=False, prog_name="matmap")
    except SystemExit:
        raise
    except _click.exceptions.NoArgsIsHelpError as exc:  # bare `matmap` / `matmap bench`: the help
        print(exc.ctx.get_help() if exc.ctx else exc.format_message())
        raise SystemExit(0) from None
    except _click.exceptions.UsageError as exc:
        where = exc.ctx.command_path if exc.ctx else "matmap"
        _fail(f"{exc.format_message().rstrip('.')} (see `{where} --help`)", USAGE)
    except typer.Abort:
        _fail("aborted", 130)
    except _click.exceptions.ClickException as exc:
        _fail(exc.format_message(), INPUT)
    except BaseException as exc:  # noqa: BLE001 - classified, or re-raised with its traceback
        known = classify(exc)
        if known is None:
            raise
        _fail(known.message, known.code)
    raise SystemExit(rv if isinstance(rv, int) else 0)


def add_version_option(app) -> None:
    """`matmap --version`: the version of the installed server package, then exit 0."""
    import typer

    def show_version(value: bool) -> None:
        if value:
            from matmap import __version__
            typer.echo(f"matmap {__version__}")
            raise typer.Exit()

    @app.callback()
    def _root(version: bool = typer.Option(False, "--version", "-V", is_eager=True, callback=show_version,
                                           help="Print the version and exit.")) -> None:
        """Material segmentation and Bayesian 3D material mapping over gRPC."""
