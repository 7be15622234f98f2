"""The command line as a whole: every command documented with an example, every option explained."""

from __future__ import annotations

import click
import pytest
from click.testing import CliRunner
from wysiwyg.cli.main import cli

COMMANDS = sorted(cli.commands)


def test_every_stage_is_a_command() -> None:
    assert set(COMMANDS) >= {"simulate", "preprocess", "inspect", "train", "evaluate", "ablate", "compare"}


@pytest.mark.parametrize("name", COMMANDS)
def test_every_option_has_its_own_help_and_the_command_an_example(name: str) -> None:
    command = cli.commands[name]
    assert command.help and "Example:" in command.help, f"{name} has no docstring with an example"
    for param in command.params:
        if isinstance(param, click.Option) and param.name != "help":
            text = (param.help or "").strip()
            assert len(text.split()) >= 3, f"{name} {param.opts[0]} has no help text"
    res = CliRunner().invoke(cli, [name, "--help"])
    assert res.exit_code == 0
    for param in command.params:
        if isinstance(param, click.Option):
            assert param.help.split()[0] in res.output  # shown, not only declared
