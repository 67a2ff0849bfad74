"""What the package's commands share: the help layout (the module docstring as written, every
option's default shown) and the one-line failure for input that cannot be used."""

from __future__ import annotations

import argparse

__all__ = ["HelpFormatter", "fail"]


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description verbatim and ``(default: ...)`` after every option whose default is a value
    (not after flags, required options and options without a default)."""

    def _get_help_string(self, action):
        text = action.help or ""
        hidden = action.default is None or action.default is False or action.default in (argparse.SUPPRESS, [])
        shown = not hidden and not action.required
        if shown and "%(default)" not in text and action.option_strings:
            text += " (default: %(default)s)"
        return text


def fail(parser: argparse.ArgumentParser, error: Exception) -> None:
    """Ends the command with ``error: MESSAGE`` on one line and exit code 2 (argparse's code for
    bad usage): a file, directory or value the command cannot use, never a traceback."""
    parser.exit(2, f"error: {error}\n")
