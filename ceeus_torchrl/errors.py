"""The one error a run reports to its user as a single line."""

from __future__ import annotations


class ConfigError(SystemExit):
    """A run that cannot start (a bad setting, a resume conflict, no CUDA, no rendering, a bad checkpoint).

    A ``SystemExit``: a command-line recipe stops with this one line and exit
    status 1, without a traceback. Library code raises it where the cause is
    the user's input, so that every recipe reports it the same way.
    """
