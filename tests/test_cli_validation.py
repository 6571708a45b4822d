"""Bad values on the command line of every subcommand: exit 2, naming the option, no traceback.

Table-driven over ``eha_hil.cli.build_parser()``: subcommands added later are covered when they
are registered. Every option taking a number must use a validator of ``eha_hil.cli.common``
(plain ``type=float`` lets ``nan`` and ``-1`` through to wherever they break), and each
validator's ``bad_examples`` are fed to every option that uses it; options with choices get a
value outside them. All of it is refused while the command line is parsed, before any work.
"""

from __future__ import annotations

import argparse

import pytest

from eha_hil.cli import build_parser, main


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def _value_options():
    """(command, option string, action) for every option or positional that takes a value."""
    for name, p in _subcommands().items():
        for action in p._actions:
            if action.nargs == 0 or isinstance(action, argparse._HelpAction):
                continue
            yield name, (action.option_strings[-1] if action.option_strings else None), action


def _cases():
    for command, option, action in _value_options():
        if action.choices is not None:
            bad = ["no-such-choice"]
        else:
            bad = list(getattr(action.type, "bad_examples", ()))
        for value in bad:
            yield pytest.param(command, option, action, value, id=f"{command} {option} {value!r}")


def test_every_numeric_option_uses_a_shared_validator():
    plain = [f"{c} {o or a.dest}" for c, o, a in _value_options() if a.type in (float, int)]
    assert not plain, (f"use a validator of eha_hil.cli.common (positive_float, rate_hz, ...) "
                       f"instead of type=float/int for: {', '.join(plain)}")


def test_the_table_covers_every_subcommand_with_numeric_options():
    covered = {p.values[0] for p in _cases()}
    assert {"demo", "run", "sim", "reset", "simulate", "paper", "check-config"} <= covered


@pytest.mark.parametrize("command, option, action, value", list(_cases()))
def test_bad_value_exits_2_naming_the_option(capsys, command, option, action, value):
    argv = [command, f"{option}={value}"] if option else [command, value]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"argument {option or action.metavar or action.dest}" in err
    assert "Traceback" not in err
