"""User-facing errors: one line that says what is wrong and what to do; the CLIs exit 2 on them."""

from __future__ import annotations

import functools
import sys
from typing import Callable, TypeVar

F = TypeVar("F", bound=Callable)


class UserError(Exception):
    """A problem with the user's input (config, manifest, store, paths), not a bug."""


class SampleError(Exception):
    """A per-sample failure (missing file, undecodable video, clip too short): recorded, build goes on."""


def run_cli(app, debug_flag: str = "--debug") -> None:
    """Run a typer app; turn UserError into one line on stderr and exit code 2 unless --debug."""
    debug = debug_flag in sys.argv
    if debug:
        sys.argv.remove(debug_flag)
    try:
        rc = app(standalone_mode=False)  # returns the code of a typer.Exit in this mode
    except UserError as e:
        if debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except SystemExit:
        raise
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    except Exception as e:  # click's usage errors carry their own exit code
        import click

        if isinstance(e, click.exceptions.ClickException):
            e.show()
            sys.exit(e.exit_code)
        if isinstance(e, click.exceptions.Exit):
            sys.exit(e.exit_code)
        if isinstance(e, click.exceptions.Abort):
            print("aborted", file=sys.stderr)
            sys.exit(1)
        raise
    if isinstance(rc, int) and rc:
        sys.exit(rc)
