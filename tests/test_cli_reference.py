"""docs/cli.md is every command's current `--help` (docs/cli_reference.py), so the reference
cannot drift from the code."""

from __future__ import annotations

from docs.cli_reference import CLI_MD, COMMANDS, reference, sections


def test_the_committed_reference_is_the_commands_help() -> None:
    assert CLI_MD.read_text() == reference(), "docs/cli.md is stale: rerun `python -m docs.cli_reference`"


def test_every_subcommand_has_its_section() -> None:
    text = CLI_MD.read_text()
    paths = [path for name, command in COMMANDS for path, _ in sections(command, name)]
    assert {"g3vla-cache build", "g3vla-eval libero", "g3vla-experiment results", "g3vla-train", "g3vla-serve"} <= set(paths)
    assert all(f"# {path}\n" in text for path in paths)


def test_the_reference_does_not_depend_on_an_earlier_help_in_this_process() -> None:
    """click caches a command's help option from the first context that asks: g3vla-train's own
    invocation (`-h, --help`) first must not change what the reference prints."""
    from click.testing import CliRunner

    from trainer.cli import main

    assert CliRunner().invoke(main, ["--help"]).exit_code == 0
    assert reference() == CLI_MD.read_text()
