"""The ``ditaeval`` command line. Thin: it only registers the command modules of each package.

Every command is wrapped by ``ditaeval.cliutil.user_errors``: an expected failure is one
line on stderr and exit code 2, never a traceback. Command modules import their heavy
dependencies (torch, viser, matplotlib) inside the commands, so ``--help`` stays fast.
"""

from __future__ import annotations

from ditaeval.agents.commands import checkpoints_app
from ditaeval.cliutil import App, OneLineUsageErrors
from ditaeval.evaluate.ablate_commands import ablate_app
from ditaeval.evaluate.commands import compare_command, report_command, run_command, table_command
from ditaeval.evaluate.failure_commands import failures_command
from ditaeval.train.commands import sweep_app, train_command
from ditaeval.viewer.commands import view_app
from ditaeval.world.commands import episodes_command, world_app

app = App(cls=OneLineUsageErrors, no_args_is_help=True, add_completion=False,
                  pretty_exceptions_enable=False,
                  help="Train, evaluate and explain object-navigation agents that learn when to stop.")

app.command("run")(run_command)
app.command("compare")(compare_command)
app.command("report")(report_command)
app.command("table")(table_command)
app.command("failures")(failures_command)
app.add_typer(ablate_app, name="ablate")
app.command("train")(train_command)
app.add_typer(sweep_app, name="sweep")
app.add_typer(view_app, name="view")
app.add_typer(world_app, name="world")
app.command("episodes")(episodes_command)
app.add_typer(checkpoints_app, name="checkpoints")


def main() -> None:
    """Console entry point."""
    app()


if __name__ == "__main__":
    main()
