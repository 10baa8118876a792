"""The one exception type for a user's mistake.

A :class:`UserError` is something the person running a command can fix: a bad option, an
unreadable input file, an output folder that is not ours. The CLI prints it as one line
naming what is wrong and exits 2. Any other exception is a bug in shapenetcoco: the CLI
prints its traceback, says it is a bug to report, and exits 1. A :class:`DiskFull` is neither:
the disk filled while a command wrote its output; one line and exit code 3, and the same
command, run again once there is room, finishes the work.
"""

from __future__ import annotations


class UserError(Exception):
    """A mistake in what the user gave (an option, an input file, an output folder)."""


class ArgError(UserError):
    """A command-line value that is wrong: the message starts with the option's name."""

    def __init__(self, arg: str, message: str):
        super().__init__(f"{arg}: {message}")


class DiskFull(Exception):
    """The disk holding a command's output filled while it wrote: one line, exit code 3 (as
    generate's stopped run); nothing half-written is left looking finished."""

    exit_code = 3
