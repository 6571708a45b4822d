"""The public API's arguments as the command line's: each keyword becomes its option, parsed by
the subcommand's own parser, so that a value is refused (and defaulted) exactly as
``eha-hil <command>`` refuses it; a refusal is a ConfigError naming the keyword."""

from __future__ import annotations

import argparse
import numbers
import os
import re
from collections.abc import Iterable
from typing import Any

from eha_hil.config import ConfigError

_ARGUMENT = re.compile(r"argument (--[\w-]+)(?:/\S+)?: (.*)", re.S)


class _RefusingParser(argparse.ArgumentParser):
    """argparse's parser, whose error raises (a library does not exit the process)."""

    def error(self, message: str):
        m = _ARGUMENT.match(message)
        if m is None:
            raise ConfigError("arguments", message)
        option, reason = m.groups()
        raise ConfigError(KEYWORD_OF.get(option, option.lstrip("-").replace("-", "_")), reason)


# options whose keyword is not the option's name
KEYWORD_OF = {"--no-check": "check"}


def parse(command, argv: list[str]) -> argparse.Namespace:
    """``argv`` parsed by the parser of ``command`` (a module of :mod:`eha_hil.cli`)."""
    parser = _RefusingParser(prog="eha-hil")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_RefusingParser)
    command.add_subparser(sub)
    return parser.parse_args(argv)


def text(value: Any) -> str:
    """A value as the command line writes it; a float exactly (its repr)."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return str(value)


class Argv(list):
    """An argument list built from keywords: None leaves an option out (the command's
    default, or the configuration's)."""

    def option(self, name: str, value: Any) -> Argv:
        if value is not None:
            self.append(f"{name}={text(value)}")
        return self

    def flag(self, name: str, on: bool | None) -> Argv:
        if on:
            self.append(name)
        return self

    def repeated(self, name: str, values: Iterable[Any] | str | None) -> Argv:
        if isinstance(values, str):     # one spec, not its characters
            values = (values,)
        for v in values or ():
            self.option(name, v)
        return self

    def listed(self, name: str, values: Iterable[Any] | str | None) -> Argv:
        """A comma-separated list option (``--controller eso,pid``)."""
        if values is not None:
            self.option(name, values if isinstance(values, str)
                        else ",".join(text(v) for v in values))
        return self
