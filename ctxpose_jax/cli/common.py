"""What the package's commands share: the help layout (the module docstring as written, every
option's default shown), the one-line failure for input that cannot be used, options declared at
their config fields, and the verification settings of the pose commands."""

from __future__ import annotations

import argparse
import inspect
import re

from ctxpose_jax.pose.verification import VerificationConfig

__all__ = [
    "HelpFormatter",
    "plain",
    "fail",
    "field_help",
    "add_field_options",
    "values_of",
    "add_region_options",
    "verification_of",
]

_ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|obj):`(~?)([\w.]+)`")


def plain(text: str) -> str:
    """``text`` without reStructuredText markup, as a terminal shows help: roles such as
    ``:class:`~a.b.C``` become their name (``C``; the full path without ``~``), double
    backquotes go."""
    text = _ROLE.sub(lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2), text)
    return text.replace("``", "")


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written but for its reST markup (:func:`plain`), and ``(default: ...)``
    after every option whose default is a value (not after flags, required options and options
    without a default)."""

    def _fill_text(self, text, width, indent):
        return super()._fill_text(plain(text), width, indent)

    def _get_help_string(self, action):
        text = plain(action.help or "")
        hidden = action.default is None or action.default is False or action.default in (argparse.SUPPRESS, [])
        shown = not hidden and not action.required
        if shown and "%(default)" not in text and action.option_strings:
            text += " (default: %(default)s)"
        return text


def fail(parser: argparse.ArgumentParser, error: Exception) -> None:
    """Ends the command with ``error: MESSAGE`` on one line and exit code 2 (argparse's code for
    bad usage): a file, directory or value the command cannot use, never a traceback."""
    parser.exit(2, f"error: {error}\n")


def field_help(cls) -> dict[str, str]:
    """Each field of the NamedTuple ``cls`` with its comment as the source declares it: the
    ``#:`` lines above the field, or the comment after it (so that an option is declared,
    and described, once: where its field is)."""
    helps, pending = {}, []
    for line in inspect.getsource(cls).splitlines():
        text = line.strip()
        if text.startswith("#:"):
            pending.append(text[2:].strip())
            continue
        field = re.match(r"(\w+)\s*:[^=]*=[^#]*(?:#:?\s*(.*))?$", text)
        if field and field.group(1) in cls._fields:
            helps[field.group(1)] = " ".join(pending) or (field.group(2) or "").strip()
        pending = []
    return helps


def add_field_options(parser: argparse.ArgumentParser, cls, choices: dict | None = None, skip=()) -> None:
    """A ``--field-name`` option per field of the NamedTuple ``cls`` (but ``skip``), typed and
    defaulted by the field's default and helped by its comment (:func:`field_help`): a bool
    is a ``--x / --no-x`` flag, a tuple ``MIN MAX`` numbers. ``choices`` maps fields to
    their allowed values."""
    helps, choices = field_help(cls), choices or {}
    for name, default in cls()._asdict().items():
        if name in skip:
            continue
        flag, text = "--" + name.replace("_", "-"), helps.get(name, "")
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=text)
        elif isinstance(default, tuple):
            parser.add_argument(flag, type=float, nargs=len(default), default=default, metavar=("MIN", "MAX"),
                                help=text)  # fmt: skip
        else:
            parser.add_argument(flag, type=type(default), default=default, choices=choices.get(name), help=text)


def values_of(args: argparse.Namespace, cls, **given):
    """The ``cls`` that :func:`add_field_options` options ``args`` describe (tuples as tuples),
    with the fields of ``given`` set as given."""
    values = {name: getattr(args, name) for name in cls._fields if name not in given}
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}, **given)


def add_region_options(parser: argparse.ArgumentParser) -> None:
    """The verification's region option (``--region-depth-step``), declared and described at its
    :class:`~ctxpose_jax.pose.verification.VerificationConfig` field."""
    add_field_options(parser, VerificationConfig, skip=tuple(f for f in VerificationConfig._fields
                                                             if f != "region_depth_step"))  # fmt: skip


def verification_of(args: argparse.Namespace):
    """The :class:`~ctxpose_jax.pose.verification.VerificationConfig` of ``--hypotheses``,
    ``--min-score`` and ``--region-depth-step``; None for ``--hypotheses 0`` (no verification)."""
    if args.hypotheses <= 0:
        return None
    return VerificationConfig(hypotheses=args.hypotheses, min_score=args.min_score,
                              region_depth_step=args.region_depth_step)  # fmt: skip
