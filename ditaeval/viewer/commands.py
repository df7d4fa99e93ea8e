"""``ditaeval view ...``: open a logged episode in the browser (viser)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ditaeval.cliutil import App, CacheDir, DataDir, count, user_errors
from ditaeval.errors import DitaevalError

view_app = App(no_args_is_help=True, help="Look at logged episodes in a 3D browser viewer (viser).")


@view_app.command("episode")
@user_errors
def episode_command(
    episode_id: Annotated[int, typer.Argument(metavar="ID", help="Episode id (the `id` of episodes.jsonl).")],
    run: Annotated[Path | None, typer.Option(
        "--run", help="Run folder; default: the main job's (runs/dita-test-s0) if it is there, else "
                      "the run written last under runs/.")] = None,
    host: Annotated[str, typer.Option("--host", help="Address to listen on (loopback by default).")] = "127.0.0.1",
    port: Annotated[int, count("--port", help="Port (0: any free one); a busy one moves to the next free port.",
                               low=0, high=65535)] = 8080,
    export_html: Annotated[Path | None, typer.Option(
        "--export-html", help="Write a standalone HTML page of the episode to FILE and exit.")] = None,
    data_dir: DataDir = None,
    cache_dir: CacheDir = None,
) -> None:
    """Show one episode in the browser, step by step.

    The scene, the trajectory with S/E/R markers, the shortest path and the agent.

    R marks a run of at least 4 consecutive rotations (RotateLeft/RotateRight) at one position.
    """
    from ditaeval.evaluate.run_folder import load_run
    from ditaeval.io import check_output_file

    if export_html is not None:
        check_output_file(export_html, "--export-html")
    if run is None:
        run, why = _default_run()
        typer.echo(f"no --run given: opening {run} ({why})", err=True)
    loaded = load_run(run, allow_unfinished=True)  # a run going on too
    loaded.record(episode_id)
    # The scenes' hashes are checked after the page is up (that loads every scene of the run).
    world = loaded.open_world(data_dir, cache_dir, check_scenes=False)
    if export_html is not None:
        from ditaeval.io import atomic_write_text
        from ditaeval.viewer.app import export_html as export

        atomic_write_text(export_html, export(loaded, world, episode_id))
        typer.echo(f"wrote {export_html} (episode {episode_id} of {loaded.folder}); open it in a browser")
        return

    from ditaeval.viewer.app import failure_categories, is_loopback, serve, wait_forever

    viewer, url, busy = serve(loaded, world, episode_id, host, port)
    try:  # from here on, Ctrl-C at any moment stops the server (its threads would keep the process alive)
        if not is_loopback(host):
            typer.echo(f"warning: --host {host} is not a loopback address: anyone who can reach this "
                       f"machine can open the viewer and read the run; leave --host out to keep it local",
                       err=True)
        if busy:
            typer.echo(f"port {port} is busy; using {viewer.server.get_port()}", err=True)
        typer.echo(f"viewer: {url}  (episode {episode_id} of {loaded.folder}; Ctrl-C to stop)")

        # The failure categories load every scene of the run: done after the page is up, in this
        # thread, so Ctrl-C never leaves a worker thread inside h5py while Python shuts down.
        try:
            if not loaded.scenes_match(world):
                typer.echo(f"warning: the scenes here differ from those {loaded.folder} was made on; "
                           f"what you see may not be what the agent saw", err=True)
            viewer.set_categories(failure_categories(world, list(loaded.records)))
        except DitaevalError as err:  # the filter stays at outcome only; the viewer keeps running
            typer.echo(f"warning: failure categories unavailable ({err}); filtering by outcome only", err=True)
        wait_forever()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    typer.echo("viewer stopped")


def _default_run() -> tuple[Path, str]:
    """The run ``view`` opens without ``--run``, and why that one: the main job's run
    (``ditaeval run --split test``'s default folder) when it is there, else the newest."""
    from ditaeval.evaluate.run_folder import EPISODES_FILE, RUNS_ROOT, latest_run
    from ditaeval.evaluate.runner import RunConfig, default_run_name

    main = Path(RUNS_ROOT) / default_run_name(RunConfig())
    if (main / EPISODES_FILE).is_file():
        return main, "the main job's run, from `ditaeval run --split test`"
    return latest_run(), "the run written last under runs/"
