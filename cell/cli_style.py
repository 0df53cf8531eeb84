"""What every command's command line shares: the help layout (each option's default shown), the program name
(``binpick bench`` when started through ``binpick``, ``python -m sim_backend.bench`` otherwise), one error style
(``error: WHAT. Fix: ...`` on stderr, exit 2) and the flag names used for the same thing everywhere.

Imports nothing of the project, so every floor may use it.
"""

from __future__ import annotations

import argparse
import sys
from contextlib import contextmanager
from typing import Iterator

#: Set by :func:`subcommand` while ``binpick`` runs one: the name usage lines show instead of ``python -m ...``.
_PROG: str | None = None

#: Exit status of a command refused for bad input (every command).
EXIT_BAD_INPUT = 2


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows each option's default; keeps the description's line breaks."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or "default" in text.lower() or action.default is argparse.SUPPRESS:
            return text  # the text says its default in words
        if action.required or (not action.option_strings
                               and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE)):
            return text  # a required option or positional has no default
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
            return text + " (default: off)" if action.default is False else text + " (default: on)"
        if action.default is None or action.default == []:
            return text + " (default: none)"
        return text + " (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors read like the commands' own: ``error: ...`` and exit 2."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        print(f"error: {message}. See '{self.prog} --help'.", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


@contextmanager
def subcommand(name: str) -> Iterator[None]:
    """While ``binpick NAME`` runs: every parser built in it shows ``binpick NAME`` as its program name."""
    global _PROG
    _PROG = name
    try:
        yield
    finally:
        _PROG = None


def prog(module_prog: str) -> str:
    """``binpick SUB`` when started through ``binpick``, else ``module_prog`` (``python -m ...``)."""
    return f"binpick {_PROG}" if _PROG else module_prog


def parser(module_prog: str, description: str | None, **kwargs) -> Parser:
    """The parser every command builds: shared help layout and error style."""
    return Parser(prog=prog(module_prog), description=description, formatter_class=HelpFormatter, **kwargs)


class _Deprecated(argparse.Action):
    """An old flag name kept working: sets the new flag's destination and warns once."""

    def __init__(self, option_strings, dest, new: str, const=True, **kwargs):
        self.new = new
        super().__init__(option_strings, dest, nargs=0, const=const, help=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"warning: {option_string} is deprecated; use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, self.const)


def add_quiet(p: argparse.ArgumentParser, what: str = "no progress bar", old: tuple[str, ...] = ()) -> None:
    """``--quiet`` (one name for 'print less' in every command); ``old`` names still work, with a warning."""
    p.add_argument("--quiet", action="store_true", help=what)
    for name in old:
        p.add_argument(name, dest="quiet", action=_Deprecated, new="--quiet", default=argparse.SUPPRESS)


def check_at_least(p: argparse.ArgumentParser, args: argparse.Namespace, minimum: int | float,
                   *flags: str) -> None:
    """Refuse (exit 2) any of ``flags`` below ``minimum``, naming the flag."""
    for flag in flags:
        v = getattr(args, flag.lstrip("-").replace("-", "_"))
        if v is not None and v < minimum:
            p.error(f"{flag} must be at least {minimum}, got {v}")



def _set_item(text: str) -> str:
    key, sep, _ = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE; write --set section.field=value, e.g. "
                                         "--set sim.physics_hz=960")
    return text


def add_set(p: argparse.ArgumentParser) -> None:
    """``--set section.field=value`` (repeatable): any config field, after the config file and before the
    command's own flags (``cell.config.parse_overrides`` reads and checks them)."""
    p.add_argument("--set", action="append", default=[], type=_set_item, metavar="SECTION.FIELD=VALUE",
                   help="set any config field (docs/config.md), after --config and before this command's own "
                        "flags; the value is TOML: 960, true, '\"text\"' or a bare word, [1, 2]; repeatable, "
                        "e.g. --set sim.physics_hz=960 --set cycle.max_cycles=3 (default: none)")


def parse_given(p: argparse.ArgumentParser, argv: list[str] | None) -> tuple[argparse.Namespace, set[str]]:
    """The parsed arguments, and the destinations of the options the command line gives (an option given its
    default value counts as given; one left out does not)."""
    args = p.parse_args(argv)
    unset = object()
    probed = [a.dest for a in p._actions if a.dest != argparse.SUPPRESS
              and not isinstance(a, (argparse._AppendAction, argparse._CountAction))]
    # argparse leaves a value already in the namespace alone where an option is not given.
    probe = p.parse_args(argv, argparse.Namespace(**{d: unset for d in probed}))
    given = {d for d in probed if getattr(probe, d) is not unset}
    given |= {a.dest for a in p._actions if isinstance(a, argparse._AppendAction) and getattr(args, a.dest, None)}
    return args, given
