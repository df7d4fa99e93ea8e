"""The interactive viewer: a viser server showing one episode of a run, with its GUI.

``serve(...)`` starts the server and returns the ``EpisodeViewer``; ``export_html(...)``
writes a standalone page (the scene, the episode and the agent replayed step by step).
"""

from __future__ import annotations

import contextlib
import io
import ipaddress
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.run_folder import Run
from ditaeval.evaluate.termination import TERMINATION_LABELS, episode_termination
from ditaeval.viewer.draw import (
    EpisodeNodes,
    agent_pose,
    draw_agent,
    draw_episode,
    draw_scene,
    frame_camera,
    read_geometry,
    scene_camera,
)
from ditaeval.viewer.episode import EpisodeTrack, episode_track, outcome_of
from ditaeval.viewer.frames import FrameSource, state_frame
from ditaeval.world.scene import ACTIONS

ALL = "all"
OUTCOMES = (ALL, "success", "failure")
DEFAULT_SPEED = 2.0  # steps per second
NO_FRAME = np.full((240, 240, 3), 235, dtype=np.uint8)


# -- server --------------------------------------------------------------------------------------
def port_is_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError:
            return False
    return True


def is_loopback(host: str) -> bool:
    """Whether every address ``host`` names is a loopback one (reachable from this machine only)."""
    try:
        addresses = {info[4][0] for info in socket.getaddrinfo(host, None)}
    except socket.gaierror:
        return False
    return all(ipaddress.ip_address(address.split("%")[0]).is_loopback for address in addresses)


def start_server(host: str, port: int, label: str):
    """A viser server on ``host``; a busy ``port`` moves to the next free one.

    Returns (server, requested port was busy). The free port is looked for here: viser's
    own search runs past 65535 in a thread and then hangs without a server.
    """
    import viser

    try:
        socket.getaddrinfo(host, port)
    except socket.gaierror:
        raise DitaevalError(f"cannot resolve host {host!r}; use an address such as 127.0.0.1") from None
    if not port_is_free(host, 0):
        raise DitaevalError(f"cannot listen on {host}; use an address of this machine such as 127.0.0.1")
    if not 0 <= port <= 65535:
        raise DitaevalError(f"--port must be between 0 and 65535 (got {port})")
    busy = port != 0 and not port_is_free(host, port)
    if busy:
        port = next((free for free in range(port + 1, 65536) if port_is_free(host, free)), None)
        if port is None:
            raise DitaevalError(f"no free port from --port up to 65535 on {host}; pick a lower --port")
    with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; the command prints the URL
        server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
    # No shadows and no environment map: both cost much (in software WebGL above all: the map's
    # prefiltering stalls a headless browser for seconds) and say nothing about an episode.
    server.scene.configure_default_lights(cast_shadow=False)
    server.scene.configure_environment_map(hdri=None)
    return server, busy


def url_of(server) -> str:
    host = server.get_host()
    return f"http://{f'[{host}]' if ':' in host else host}:{server.get_port()}"


def failure_categories(world, records: list[dict]) -> dict[int, str]:
    """Failure category of every failed episode (``ditaeval.evaluate.failures``)."""
    from ditaeval.evaluate.failures import categorize_records, goal_regions

    failed = [r for r in records if not r["success"]]
    table = categorize_records(failed, goal_regions(world, failed))
    return dict(zip(table["id"].tolist(), table["category"].tolist(), strict=True))


def step_markdown(track: EpisodeTrack, step: int) -> str:
    """The panel text of one step (``step == T`` is the state after the last action)."""
    record = track.record
    distance = int(track.distances[step])
    far = "unreachable" if distance < 0 else f"{distance} moves ({distance + 1} with Done)"
    if step == track.num_steps:
        return (f"**Final state** (after {track.num_steps} actions)  \n"
                f"state `{record['final_state']}`  \n"
                f"distance to the nearest goal: {far}  \n"
                f"episode {'succeeded' if record['success'] else 'failed'}, ended by "
                f"{record['ended_by']}")
    info = record["steps"][step]

    def number(value):
        return "n/a" if value is None else f"{float(value):.4f}"

    policy_action = info["policy_action"]  # -1: no policy (oracle)
    policy = ACTIONS[policy_action] if 0 <= policy_action < len(ACTIONS) else "n/a"
    return (f"**Step {step}** of {track.num_steps}: **{ACTIONS[int(info['action'])]}**  \n"
            f"state `{info['state']}`  \n"
            f"p_lambda (policy Done): {number(info['p_lambda'])}  \n"
            f"p_d (judge stop): {number(info['p_d'])}  \n"
            f"control decision: {info['decision']} (policy alone: {policy})  \n"
            f"target detected: {'yes' if info['detected'] else 'no'}, "
            f"visible: {'yes' if info['visible'] else 'no'}  \n"
            f"distance to the nearest goal: {far}")


def termination_lines(record: dict) -> list[str]:
    """The episode's termination figures (``evaluate/termination.py``), one panel line each."""
    figures = episode_termination(record)

    def at(step: int) -> str:
        return "never" if step < 0 else f"step {step}"

    policy_done = str(figures["policy_done"]) if figures["has_policy"] else "n/a (no policy)"
    return [f"termination: **{figures['category']}** ({TERMINATION_LABELS[figures['category']]})",
            f"first sight (target detected): {at(figures['first_detected'])} · first visible: "
            f"{at(figures['first_visible'])}",
            f"policy Done calls: {policy_done} · Done taken: {figures['done_taken']} · "
            f"fused Done: {figures['fused']}",
            f"judge vetoes: {figures['vetoes']} ({figures['vetoes_visible']} with the target visible)"]


def episode_markdown(track: EpisodeTrack, category: str | None) -> str:
    record = track.record
    outcome = outcome_of(record)
    if category:
        outcome += f" ({category})"
    lines = [f"**Episode {record['id']}** · {record['scene']} ({record['room']})",
             f"target **{record['target']}** · agent {record['agent']}",
             f"{outcome} · {record['length']} actions, optimal "
             f"{record['optimal_length']}, SPL {record['spl']:.3f}",
             ""]
    lines += [f"- **{m.label}**: {m.text}" for m in track.markers]
    lines.append("- green: goal states (target visible) and the shortest path to the nearest one")
    return ("  \n".join(lines[:3]) + "\n\n" + "  \n".join(termination_lines(record)) + "\n\n"
            + "\n".join(lines[4:]))


# -- the viewer ----------------------------------------------------------------------------------
@dataclass
class _Shown:
    scene_name: str
    target_class: int
    track: EpisodeTrack
    nodes: EpisodeNodes


class EpisodeViewer:
    """One episode of a run in a viser server, with playback and an episode picker.

    Every GUI element is shared by all connected browsers. Scene drawing happens under one
    lock, so a slider move and a playback tick never interleave.
    """

    def __init__(self, server, run: Run, world, episode_id: int):
        self.server = server
        self.run = run
        self.world = world
        self.categories: dict[int, str] = {}
        self._lock = threading.RLock()
        self._shown: _Shown | None = None
        self._scene_root = None
        self._episode_root = None
        self._agent = None
        self._labels: list = []
        self._grid = None
        self._frames: FrameSource | None = None
        self._stop = threading.Event()
        self._build_gui()
        self.show_episode(episode_id)
        self._player = threading.Thread(target=self._play_loop, name="viewer-playback", daemon=True)
        self._player.start()

    # -- GUI ---------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        ids = self.run.ids
        with gui.add_folder("Playback"):
            self.slider = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
            self.playing = gui.add_checkbox("Play", initial_value=False)
            self.speed = gui.add_slider("Speed (steps/s)", min=0.5, max=10.0, step=0.5, initial_value=DEFAULT_SPEED)
        with gui.add_folder("Current step"):
            self.step_panel = gui.add_markdown("")
            self.frame = gui.add_image(NO_FRAME, label="Egocentric view (detected boxes)")
            self.no_frame = gui.add_markdown("This data has no frames (offline AI2-THOR data); the built-in world "
                                             "has them.", visible=False)
        with gui.add_folder("Episode"):
            self.summary = gui.add_markdown("")
            self.outcome = gui.add_dropdown("Outcome", OUTCOMES, initial_value=ALL)
            self.category = gui.add_dropdown("Failure category", (ALL,), initial_value=ALL,
                                             hint="Filled in once the failures are categorized")
            self.picker = gui.add_dropdown("Episode", tuple(str(i) for i in ids), initial_value=str(ids[0]))
            self.previous = gui.add_button("Previous episode")
            self.next = gui.add_button("Next episode")
        with gui.add_folder("Display"):
            self.show_object_labels = gui.add_checkbox("Object labels", initial_value=False,
                                                      hint="Names of the non-target instances")
            self.show_marker_labels = gui.add_checkbox("Marker labels", initial_value=True)
            self.show_goals = gui.add_checkbox("Goal states", initial_value=True)
            self.show_shortest = gui.add_checkbox("Shortest path", initial_value=True)
            self.show_grid = gui.add_checkbox("Reachable grid", initial_value=True)

        self.slider.on_update(lambda _: self.set_step(int(self.slider.value)))
        self.picker.on_update(lambda _: self._pick(self.picker.value))
        self.outcome.on_update(lambda _: self._refilter())
        self.category.on_update(lambda _: self._refilter())
        self.previous.on_click(lambda _: self._advance(-1))
        self.next.on_click(lambda _: self._advance(+1))
        for box in (self.show_object_labels, self.show_marker_labels, self.show_goals, self.show_shortest,
                    self.show_grid):
            box.on_update(lambda _: self._apply_visibility())

    def set_categories(self, categories: dict[int, str]) -> None:
        """Enable the failure-category filter (computed after the server is up)."""
        from ditaeval.evaluate.failures import FAILURE_CATEGORIES

        with self._lock:
            self.categories = dict(categories)
            present = [c for c in FAILURE_CATEGORIES if c in set(categories.values())]
            self.category.options = (ALL, *present)
            if self._shown is not None:
                self.summary.content = episode_markdown(self._shown.track, self.categories.get(
                    int(self._shown.track.record["id"])))

    def filtered_ids(self) -> list[int]:
        """Episode ids that pass the outcome and category filters."""
        outcome, category = self.outcome.value, self.category.value
        ids = []
        for record in self.run.records:
            if outcome != ALL and outcome_of(record) != outcome:
                continue
            if category != ALL and self.categories.get(record["id"]) != category:
                continue
            ids.append(record["id"])
        return ids

    def _refilter(self) -> None:
        with self._lock:
            ids = self.filtered_ids()
            if not ids:
                self.picker.options = ("none",)
                self.picker.value = "none"
                return
            self.picker.options = tuple(str(i) for i in ids)
            current = int(self._shown.track.record["id"]) if self._shown else ids[0]
            self.picker.value = str(current if current in ids else ids[0])

    def _pick(self, value: str) -> None:
        if value.isdigit() and self._shown is not None and int(value) != int(self._shown.track.record["id"]):
            self.show_episode(int(value))

    def _advance(self, direction: int) -> None:
        with self._lock:
            ids = self.filtered_ids() or self.run.ids
            current = int(self._shown.track.record["id"])
            later = [i for i in ids if (i - current) * direction > 0]
            if later:
                target = min(later) if direction > 0 else max(later)
                self.show_episode(target)

    # -- drawing -----------------------------------------------------------------------------
    def show_episode(self, episode_id: int) -> None:
        record = self.run.record(episode_id)
        with self._lock:
            scene = self.world.load(record["scene"])
            track = episode_track(scene, record)
            folder = self.world.scene_folder(scene.name)
            geometry = read_geometry(folder)
            self.camera = scene_camera(geometry)
            same_scene = (self._shown is not None and self._shown.scene_name == scene.name
                          and self._shown.target_class == track.target_class)
            if not same_scene:
                if self._scene_root is not None:
                    self._scene_root.remove()
                self._scene_root = self.server.scene.add_frame("/scene", show_axes=False)
                self._labels, self._grid = draw_scene(self.server, scene, geometry, track.target_class)
                if self._frames is not None:
                    self._frames.close()
                self._frames = FrameSource(folder)
            if self._episode_root is not None:
                self._episode_root.remove()
            self._episode_root = self.server.scene.add_frame("/episode", show_axes=False)
            nodes = draw_episode(self.server, scene, track)
            self._shown = _Shown(scene.name, track.target_class, track, nodes)
            self.scene = scene
            if self._agent is None:
                self._agent = draw_agent(self.server, scene, int(track.states[0]), self.camera)
            self.summary.content = episode_markdown(track, self.categories.get(int(record["id"])))
            if self.picker.value != str(record["id"]) and str(record["id"]) in self.picker.options:
                self.picker.value = str(record["id"])
            self.playing.value = False
            self.slider.max = max(track.num_steps, 1)
            self.slider.value = 0
            self._apply_visibility()
            self.set_step(0)
            if not same_scene:
                frame_camera(self.server, scene)

    def set_step(self, step: int) -> None:
        """Move the agent to ``step`` (0..T) and update the step panel and the frame."""
        with self._lock:
            track = self._shown.track
            step = int(np.clip(step, 0, track.num_steps))
            state = int(track.states[step])
            wxyz, position = agent_pose(self.scene, state, self.camera)
            self._agent.wxyz = wxyz
            self._agent.position = position
            self.step_panel.content = step_markdown(track, step)
            image = state_frame(self._frames, self.scene, state, track.target_class)
            self.frame.visible = image is not None
            self.no_frame.visible = image is None
            if image is not None:
                self.frame.image = image
            if int(self.slider.value) != step:
                self.slider.value = step

    def _apply_visibility(self) -> None:
        with self._lock:
            for label in self._labels:
                label.visible = self.show_object_labels.value
            nodes = self._shown.nodes if self._shown else None
            if nodes is not None:
                for label in nodes.marker_labels:
                    label.visible = self.show_marker_labels.value
                for node in nodes.goal_nodes:
                    node.visible = self.show_goals.value
                if nodes.shortest_path is not None:
                    nodes.shortest_path.visible = self.show_shortest.value
            if self._grid is not None:
                self._grid.visible = self.show_grid.value

    # -- playback ----------------------------------------------------------------------------
    def _play_loop(self) -> None:
        while not self._stop.is_set():
            speed = float(self.speed.value)
            self._stop.wait(1.0 / max(speed, 0.1))
            if not self.playing.value or self._stop.is_set():
                continue
            with self._lock:
                step = int(self.slider.value)
                if step >= self._shown.track.num_steps:
                    self.playing.value = False
                else:
                    self.set_step(step + 1)

    def close(self) -> None:
        """Stop playback and the server (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._player.join(timeout=2.0)
        if self._frames is not None:
            self._frames.close()
        self.server.stop()


def serve(run: Run, world, episode_id: int, host: str = "127.0.0.1", port: int = 8080):
    """Start the viewer; returns (viewer, url, requested port was busy)."""
    run.record(episode_id)  # an unknown id fails before a server starts
    server, busy = start_server(host, port, label=f"ditaeval · {run.name}")
    try:
        viewer = EpisodeViewer(server, run, world, episode_id)
    except BaseException:
        server.stop()
        raise
    return viewer, url_of(server), busy


def export_html(run: Run, world, episode_id: int, seconds_per_step: float = 1.0 / DEFAULT_SPEED,
                dark_mode: bool = False) -> str:
    """A standalone HTML page of one episode: the scene, the markers, and the agent replayed.

    The page embeds viser's client and the recorded scene (no server needed to view it);
    its playback bar steps the agent's frustum through the episode.
    """
    record = run.record(episode_id)
    server, _ = start_server("127.0.0.1", 0, label=f"ditaeval · {run.name}")
    try:
        scene = world.load(record["scene"])
        track = episode_track(scene, record)
        geometry = read_geometry(world.scene_folder(scene.name))
        camera = scene_camera(geometry)
        server.scene.add_frame("/scene", show_axes=False)
        draw_scene(server, scene, geometry, track.target_class)
        server.scene.add_frame("/episode", show_axes=False)
        draw_episode(server, scene, track)
        agent = draw_agent(server, scene, int(track.states[0]), camera)
        frame_camera(server, scene)
        serializer = server.get_scene_serializer()
        for state in track.states[1:].tolist():
            serializer.insert_sleep(seconds_per_step)
            agent.wxyz, agent.position = agent_pose(scene, int(state), camera)
        serializer.insert_sleep(seconds_per_step)
        return serializer.as_html(dark_mode=dark_mode)
    finally:
        server.stop()


def wait_forever() -> None:
    """Block until Ctrl-C (KeyboardInterrupt reaches the caller, which stops the server).

    Short sleeps: a SIGINT that the OS hands to one of the server's threads does not wake
    the main thread, whose pending KeyboardInterrupt is raised at its next wake-up.
    """
    while True:
        time.sleep(0.25)
