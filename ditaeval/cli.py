"""The ``ditaeval`` command line. Thin: parsing and printing; the work lives in the packages.

Every command is wrapped by ``ditaeval.cliutil.user_errors``: an expected failure is one
line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
                  help="Train, evaluate and explain object-navigation agents that learn when to stop.")


def _register() -> None:
    from ditaeval.world.commands import episodes_command, world_app

    app.add_typer(world_app, name="world")
    app.command("episodes")(episodes_command)
    from ditaeval.train.commands import train_command
    app.command("train")(train_command)
    from ditaeval.evaluate.commands import compare_command, report_command, run_command
    app.command("run")(run_command)
    app.command("compare")(compare_command)
    app.command("report")(report_command)
    from ditaeval.evaluate.ablate_commands import ablate_app, failures_command
    app.command("failures")(failures_command)
    app.add_typer(ablate_app, name="ablate")
    from ditaeval.viewer.commands import view_app
    app.add_typer(view_app, name="view")
    from ditaeval.agents.commands import checkpoints_app
    app.add_typer(checkpoints_app, name="checkpoints")


_register()


def main() -> None:
    """Console entry point."""
    app()


if __name__ == "__main__":
    main()
