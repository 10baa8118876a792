"""What every ``shapenetcoco`` command does with an exception: the one place it is decided.

- a :class:`errors.UserError` (a bad option, an unreadable input, an OUT that is not ours)
  is one line on stderr, ``<command path>: error: <what>``, and exit code 2;
- a :class:`errors.DiskFull` (the disk filled while a command wrote) is such a line and exit
  code 3;
- any other exception is a bug: its traceback, a line asking for a report, exit code 1;
- a closed stdout (``shapenetcoco verify OUT | head``) ends the command quietly.

:class:`CommandGroup` applies this to every command below a group; ``cli.main`` and the
``model`` group are such groups.
"""

from __future__ import annotations

import os
import sys
import traceback

import click

from . import __version__
from .errors import DiskFull, UserError

EXIT_BUG = 1
EXIT_USAGE = 2
EXIT_DISK_FULL = 3
BUG_REPORT = ("shapenetcoco {version}: this is a bug in shapenetcoco, not a mistake in your input; "
              "please report it with the traceback above and the command you ran")


def command_name(ctx: click.Context) -> str:
    """``shapenetcoco <group> <command>`` of the subcommand ``ctx`` is running, whatever the
    program was started as (``python -m shapenetcoco.cli``, a test runner)."""
    names = [ctx.invoked_subcommand] if ctx.invoked_subcommand else []
    while ctx.parent is not None:
        names.append(ctx.info_name)
        ctx = ctx.parent
    return " ".join(["shapenetcoco", *reversed(names)])


class CommandGroup(click.Group):
    """A click group whose subcommands' exceptions end as the module docstring says."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except UserError as exc:
            click.echo(f"{command_name(ctx)}: error: {exc}", err=True)
            ctx.exit(EXIT_USAGE)
        except DiskFull as exc:
            click.echo(f"{command_name(ctx)}: error: {exc}", err=True)
            ctx.exit(EXIT_DISK_FULL)
        except (click.exceptions.Exit, click.ClickException, click.Abort):
            raise
        except BrokenPipeError:  # the reader of stdout went away: nothing left to say
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            ctx.exit(EXIT_BUG)
        except Exception:
            click.echo(traceback.format_exc().rstrip(), err=True)
            click.echo(BUG_REPORT.format(version=__version__), err=True)
            ctx.exit(EXIT_BUG)
