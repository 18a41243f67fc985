"""``invaders view``: a human episode and an agent's episode side by side in rerun.

One shared timeline, ``agent_step`` (plus ``game_time`` in seconds), carries both game screens
at full resolution, score and lives, the action taken each step, the agent's action
probabilities as a bar chart, and, where there is a discriminator, ``-ln(1 - D(s, a))`` for
both, and the log-likelihood of the human's action under the agent's policy. A blueprint lays it
out: the two screens side by side, the probabilities beside them, the plots beneath. The
viewer only reads recordings; the agent's episode is a rollout recording (made on the fly from
the human episode's seed when ``--agent`` is given without ``--rollout``).

With ``--at SECONDS`` (issue 37) it shows a takeover instead: the person's next ``--steps`` agent
steps and the agent's, both played from the emulator state at that recorded moment
(:func:`takeover_view`, docs/takeover.md), on the same timeline and in the same layout.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

from analysis.rollout import episode_rng, rollout, safe_name
from collector.env import ACTION_NAMES, FRAME_RATE
from collector.errors import InvadersError
from collector.objects import episode_object_observations, is_objects
from collector.outputs import atomic_write, check_complete, check_target, writable_folder
from collector.recording import Episode, Recording
from collector.replay import EpisodeFrames
from collector.takeover import (
    WARMUP_STEPS,
    Continuations,
    StartState,
    continuation_header,
    start_at,
    start_states,
)
from models.networks import discriminator_reward, observation_of
from models.policy import (
    CheckpointRef,
    HybridPolicy,
    HybridSpec,
    Policy,
    agent_spec,
    build,
    load_discriminator,
    require_env,
    require_observation,
    sample_actions,
)

APP_ID = "invaders-lab"
HUMAN_COLOUR = [66, 135, 245]
AGENT_COLOUR = [245, 120, 66]
LOGLIK_COLOUR = [90, 200, 90]
# Plot values are action indices; the names go in the title so the view reads alone.
ACTION_KEY = "0 NOOP, 1 FIRE, 2 RIGHT, 3 LEFT, 4 R+FIRE, 5 L+FIRE"
assert len(ACTION_NAMES) == 6 and ACTION_NAMES[4] == "RIGHTFIRE"
# rerun 0.41's BarChart has no tick labels: each action is its own one-bar chart at its index,
# in its own colour. Its legend would lie over the bars (a plot legend sits inside the plot, and
# a bar of any height can be under it), so the colours are named in a text panel beneath.
ACTION_COLOURS = [
    [150, 150, 150],
    [230, 80, 80],
    [80, 160, 240],
    [240, 180, 60],
    [170, 100, 230],
    [90, 200, 160],
]
ACTION_COLOUR_NAMES = ("grey", "red", "blue", "yellow", "purple", "green")
#: the bars' key, logged as a markdown text document beneath the bar chart
BAR_KEY_ENTITY = "pi_key"
BAR_KEY = "Bars, left to right: " + ", ".join(
    f"**{name}** {colour}" for name, colour in zip(ACTION_NAMES, ACTION_COLOUR_NAMES, strict=True)
)
DISC_ENTITIES = ("plots/policy/disc_reward_human", "plots/policy/disc_reward_agent")


def episode_title(side: str, episode: Episode) -> str:
    """``Human: P01 (human), episode 0, seed 7``: who played, from the file, for a view's title."""
    rec = episode.recording
    who = rec.source if rec.source.endswith(rec.player) else f"{rec.player} ({rec.source})"
    return f"{side}: {who}, episode {episode.index}, seed {episode.seed}"


def blueprint(
    has_policy: bool,
    human_title: str = "Human",
    agent_title: str = "Agent",
    has_discriminator: bool = False,
    steps_per_second: float = FRAME_RATE / 4,
):
    """Two game views side by side (the probabilities beside them), the plots beneath.

    ln pi(human action) has a plot of its own, without a legend (a legend's box sits on the
    lines it names); the discriminator's two rewards share one, their colours in its title.
    """
    top = [
        rrb.Spatial2DView(origin="human", name=human_title),
        rrb.Spatial2DView(origin="agent", name=agent_title),
    ]
    if has_policy:
        top.append(
            rrb.Vertical(
                rrb.BarChartView(
                    origin="pi",
                    name="Agent's pi(a | s)",
                    plot_legend=rrb.PlotLegend(visible=False),  # the key beneath names the bars
                ),
                rrb.TextDocumentView(origin=BAR_KEY_ENTITY, name="Key"),
                row_shares=[5, 1],
            )
        )
    plots: list = [
        rrb.TimeSeriesView(origin="plots/score", name="Score"),
        rrb.TimeSeriesView(origin="plots/lives", name="Lives"),
        rrb.TimeSeriesView(origin="plots/action", name=f"Action: {ACTION_KEY}"),
    ]
    policy_plots = []
    if has_policy:
        policy_plots.append(
            rrb.TimeSeriesView(
                origin="plots/policy/human_loglik",
                name="ln pi(human action) under the agent",
                plot_legend=rrb.PlotLegend(visible=False),
            )
        )
    if has_discriminator:
        policy_plots.append(
            rrb.TimeSeriesView(
                origin="plots/policy",
                contents=[f"+ /{e}" for e in DISC_ENTITIES],
                name="Discriminator reward -ln(1 - D): human blue, agent orange",
                plot_legend=rrb.PlotLegend(visible=False),
            )
        )
    if policy_plots:
        plots.append(rrb.Vertical(*policy_plots))
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*top, column_shares=[2, 2, 1][: len(top)]),
            rrb.Horizontal(*plots),
            row_shares=[3, 2],
        ),
        # Opens on the agent-step timeline at the end, with every plot filled in; scrub back.
        # steps_per_second (FRAME_RATE / frame_skip: 15) plays at the game's own speed.
        rrb.TimePanel(
            timeline="agent_step", play_state="following", fps=steps_per_second, state="collapsed"
        ),
        collapse_panels=True,
    )


@dataclass
class Stream:
    """One side of the view: an episode at the agent's timescale."""

    name: str
    episode: Episode

    def per_step(self) -> dict[str, np.ndarray]:
        ep = self.episode
        view = ep.agent_view()
        k = ep.recording.env_config.frame_skip  # emulator frames per agent step
        ends = np.minimum(np.arange(len(view.actions)) * k + k - 1, ep.length - 1)
        return {
            "actions": view.actions,
            "score": np.cumsum(ep.rewards, dtype=np.int64)[ends],
            # frames-only imports do not know the lives: -1
            "lives": ep.lives[ends] if ep.lives is not None else np.full(len(ends), -1),
            "frames": ends,
        }


@torch.inference_mode()
def _policy_series(policy: Policy | None, disc, episode: Episode, human_actions=None):
    """Per agent step: probabilities (T, 6), ln pi of given actions, discriminator reward."""
    if policy is None and disc is None:
        return None, None, None
    reads = policy.observation if policy is not None else observation_of(disc)
    if is_objects(reads):  # issue 32: what an objects policy (or discriminator) reads
        obs = episode_object_observations(episode, reads)
    else:
        obs = np.stack(list(episode.agent_observations()))
    actions = episode.agent_view().actions if human_actions is None else human_actions
    return _series(policy, disc, obs, actions)


@torch.inference_mode()
def _series(policy: Policy | None, disc, obs: np.ndarray, actions: np.ndarray):
    """:func:`_policy_series` on given observations (T, ...) and the actions taken on them."""
    probs = policy.probabilities(obs) if policy is not None else None
    loglik = (
        np.log(np.maximum(probs[np.arange(len(actions)), actions], 1e-300))
        if (policy is not None)
        else None
    )
    reward = None
    if disc is not None:
        t = torch.from_numpy(obs).to(next(disc.parameters()).device)
        a = torch.from_numpy(np.asarray(actions, dtype=np.int64)).to(t.device)
        reward = discriminator_reward(disc(t, a)).double().cpu().numpy()
    return probs, loglik, reward


@dataclass
class Side:
    """One side of the timeline: ``screen(k)``, ``score`` and ``lives`` at each of its steps, and
    the action taken at each (``actions``). A whole episode shows one screen per action, the one
    after it; a takeover one more: the start, before its first action."""

    screen: Callable[[int], np.ndarray]
    score: np.ndarray
    lives: np.ndarray  # -1: unknown (a frames-only import)
    actions: np.ndarray


def stream_view(
    human: Episode,
    agent: Episode,
    policy: Policy | None = None,
    disc=None,
    max_steps: int | None = None,
) -> int:
    """Log both episodes into the current rerun recording; returns the steps logged."""
    frames = {"human": EpisodeFrames(human), "agent": EpisodeFrames(agent)}
    agent_probs, _, agent_reward = _policy_series(policy, disc, agent)
    _, human_loglik, human_reward = _policy_series(policy, disc, human)
    sides = {}
    for name, ep in (("human", human), ("agent", agent)):
        d = Stream(name, ep).per_step()
        screen = lambda k, f=frames[name], ends=d["frames"]: f[int(ends[k])]  # noqa: E731
        sides[name] = Side(screen, d["score"], d["lives"], d["actions"])
    try:
        return log_timeline(
            sides,
            human.recording.env_config.frame_skip,
            agent_probs=agent_probs,
            human_loglik=human_loglik,
            human_reward=human_reward,
            agent_reward=agent_reward,
            max_steps=max_steps,
        )
    finally:
        for f in frames.values():
            f.close()


def log_timeline(
    sides: dict[str, Side],
    frame_skip: int,
    *,
    agent_probs: np.ndarray | None = None,
    human_loglik: np.ndarray | None = None,
    human_reward: np.ndarray | None = None,
    agent_reward: np.ndarray | None = None,
    max_steps: int | None = None,
    first_step: int = 0,
) -> int:
    """Log the ``human`` and ``agent`` sides, step by step on the ``agent_step`` timeline (from
    0), into the current rerun recording; ``game_time`` counts from agent step ``first_step`` of
    the game. Returns the steps logged."""
    # Only styles are static: static data would shadow every temporal value on the same entity.
    for name, colour in (("human", HUMAN_COLOUR), ("agent", AGENT_COLOUR)):
        for plot in ("score", "lives"):
            style = rr.SeriesLines(colors=[colour], names=name, interpolation_mode="StepAfter")
            rr.log(f"plots/{plot}/{name}", style, static=True)
        dots = rr.SeriesPoints(colors=[colour], names=name, markers="circle", marker_sizes=1.5)
        rr.log(f"plots/action/{name}", dots, static=True)
    for entity, label, colour in (
        ("human_loglik", "ln pi(human action)", LOGLIK_COLOUR),
        ("disc_reward_human", "-ln(1 - D) human", HUMAN_COLOUR),
        ("disc_reward_agent", "-ln(1 - D) agent", AGENT_COLOUR),
    ):
        rr.log(f"plots/policy/{entity}", rr.SeriesLines(colors=[colour], names=label), static=True)
    if agent_probs is not None:
        key = rr.TextDocument(BAR_KEY, media_type=rr.MediaType.MARKDOWN)
        rr.log(BAR_KEY_ENTITY, key, static=True)
    steps = max(len(s.score) for s in sides.values())
    if max_steps is not None:
        steps = min(steps, max_steps)
    for k in range(steps):
        rr.set_time("agent_step", sequence=k)
        rr.set_time("game_time", duration=(first_step + k) * frame_skip / FRAME_RATE)
        for name, s in sides.items():
            if k < len(s.score):
                rr.log(f"{name}/frame", rr.Image(s.screen(k)))
                rr.log(f"plots/score/{name}", rr.Scalars(float(s.score[k])))
                if s.lives[k] >= 0:  # -1: unknown (a frames-only import)
                    rr.log(f"plots/lives/{name}", rr.Scalars(float(s.lives[k])))
            if k < len(s.actions):
                rr.log(f"plots/action/{name}", rr.Scalars(float(s.actions[k])))
                rr.log(f"{name}/action", rr.TextLog(ACTION_NAMES[int(s.actions[k])]))
        if agent_probs is not None and k < len(agent_probs):
            for a, name in enumerate(ACTION_NAMES):
                bar = rr.BarChart([agent_probs[k][a]], abscissa=[a], color=ACTION_COLOURS[a])
                rr.log(f"pi/{a}_{name}", bar)
        if human_loglik is not None and k < len(human_loglik):
            rr.log("plots/policy/human_loglik", rr.Scalars(float(human_loglik[k])))
        if human_reward is not None and k < len(human_reward):
            rr.log("plots/policy/disc_reward_human", rr.Scalars(float(human_reward[k])))
        if agent_reward is not None and k < len(agent_reward):
            rr.log("plots/policy/disc_reward_agent", rr.Scalars(float(agent_reward[k])))
    return steps


def _agent_episode(human: Episode, rollout_file: str | None, policy, workdir: Path) -> Episode:
    if rollout_file:
        rec = Recording(rollout_file)
        if not len(rec):
            raise InvadersError(f"{rollout_file} has no episodes")
        same_seed = [e for e in rec if e.seed == human.seed]
        if same_seed:
            return same_seed[0]
        first = rec.episodes[0]
        print(
            f"note: {rollout_file} has no episode with the human's seed {human.seed}; showing "
            f"its episode {first.index} (seed {first.seed}), which starts from another screen",
            file=sys.stderr,
        )
        return first
    paths = rollout(
        policy,
        workdir,
        episodes=1,
        num_envs=1,
        seed=human.seed,
        config=policy.env_config,  # the agent plays in the environment it was trained in
        store_frames=True,
        progress=False,
    )
    return Recording(paths[0]).episodes[0]


@dataclass
class Takeover:
    """What ``view --at`` shows: the person's next steps and the agent's from one start, played
    into the recording ``path`` (frames stored: read back step by step as they are logged)."""

    path: Path
    start: StartState
    start_screen: np.ndarray
    score: dict[str, np.ndarray]  # the game's score at the start and after each step
    lives: dict[str, np.ndarray]
    agent_probs: np.ndarray  # (steps, 6): what the agent drew each of its actions from
    human_loglik: np.ndarray | None
    human_reward: np.ndarray | None
    agent_reward: np.ndarray | None

    def log(self) -> int:
        """Log both sides (step 0: the start, then one step after another); returns the steps
        logged."""
        with Recording(self.path) as rec:
            k = rec.env_config.frame_skip
            frames = {name: EpisodeFrames(ep) for name, ep in zip(SIDES, rec.episodes, strict=True)}
            try:
                sides = {}
                for name, f in frames.items():
                    ep = f.episode

                    def screen(t: int, f=f, ep=ep) -> np.ndarray:
                        return self.start_screen if t == 0 else f[min(t * k, ep.length) - 1]

                    actions = ep.agent_view().actions
                    sides[name] = Side(screen, self.score[name], self.lives[name], actions)
                return log_timeline(
                    sides,
                    k,
                    agent_probs=self.agent_probs,
                    human_loglik=self.human_loglik,
                    human_reward=self.human_reward,
                    agent_reward=self.agent_reward,
                    first_step=self.start.moment.step,
                )
            finally:
                for f in frames.values():
                    f.close()


#: The two sides of a view, in the order a takeover plays them.
SIDES = ("human", "agent")


def takeover_step(human: Episode, at_seconds: float) -> int:
    """The agent step of ``human`` nearest ``at_seconds`` of game time, where a takeover can
    start (past the warm-up, before the person's last step), or one sentence."""
    if not (math.isfinite(at_seconds) and at_seconds >= 0):
        raise InvadersError(f"--at must be a number of seconds of at least 0, not {at_seconds}")
    k = human.recording.env_config.frame_skip
    where = f"{human.recording.path} episode {human.index}"
    last = human.length // k - 1  # the person's last step begins here
    step = round(at_seconds * FRAME_RATE / k)
    if step > last:
        raise InvadersError(
            f"--at {at_seconds:g} s is beyond {where}, whose last agent step begins at "
            f"{last * k / FRAME_RATE:.2f} s"
        )
    first = WARMUP_STEPS + 1
    if step < first:
        raise InvadersError(
            f"--at {at_seconds:g} s is too early: a takeover starts at least {first} agent steps "
            f"({first * k / FRAME_RATE:.2f} s) into the episode, after the {WARMUP_STEPS} steps "
            "that fill the agent's observation"
        )
    return step


def takeover_view(
    human: Episode, policy: Policy, disc, at_seconds: float, steps: int, workdir: Path
) -> Takeover:
    """The person's next ``steps`` agent steps of ``human`` and ``policy``'s, both from the
    emulator state at the agent step nearest ``at_seconds`` (collector.takeover's verified
    replay: :func:`collector.takeover.start_states`), played into ``workdir``.

    Both are continuations played in the agent's env from that state
    (:class:`collector.takeover.Continuations`): the person's replays their recorded actions
    and is checked against the recording frame by frame (RAM, rewards, lives), so what it shows
    is what they saw; the agent's draws each action from its probabilities with
    ``episode_rng(seed, 0)``, the stream of a rollout of the episode's seed. The person's side
    ends early where their game does."""
    rec = human.recording
    cfg = rec.env_config
    k = cfg.frame_skip
    step = takeover_step(human, at_seconds)
    shown = min(steps, human.length // k - step)  # the person's whole steps left
    actions = human.agent_view().actions[step : step + shown]
    held = human.actions[step * k : (step + shown) * k].reshape(shown, k)
    if not (held == held[:, :1]).all():
        raise InvadersError(
            f"{rec.path} episode {human.index} changes action inside agent steps after "
            f"{at_seconds:g} s, so the agent's env cannot replay the person's next steps"
        )
    [start] = start_states([start_at(rec.path, human.index, step)])
    series: dict[str, list] = {"probs": [], "loglik": [], "human": [], "agent": []}
    start_screen: list[np.ndarray] = []  # the same for both sides
    rng = episode_rng(human.seed, 0)
    path = workdir / "takeover.h5"
    header = continuation_header(cfg, safe_name(policy.name), human.seed, steps)
    with Continuations(
        cfg, path, header, observation=policy.observation, store_frames=True
    ) as played:

        def person(obs, _ram, _lives) -> int:
            if not series["loglik"]:  # at the start
                start_screen.append(played.ale.getScreenRGB().copy())
            a = int(actions[len(series["loglik"])])
            _, loglik, reward = _series(policy, disc, np.asarray(obs)[None], np.array([a]))
            series["loglik"].append(loglik[0])
            series["human"] += [] if reward is None else [reward[0]]
            return a

        def agent(obs, _ram, _lives) -> int:
            p = policy.probabilities(np.asarray(obs)[None])[0]
            series["probs"].append(p)
            a = int(sample_actions(p[None], np.array([rng.random()]))[0])
            if disc is not None:
                series["agent"].append(_series(None, disc, np.asarray(obs)[None], [a])[2][0])
            return a

        for act, n in ((person, shown), (agent, steps)):
            played.play(start, act, n)
    score, lives = {}, {}
    with Recording(path) as played_rec:
        base = int(human.rewards[: start.moment.frame].sum(dtype=np.int64))
        for name, ep in zip(SIDES, played_rec.episodes, strict=True):
            if name == "human":
                _check_person(human, ep, start.moment.frame, shown * k)
            ends = np.minimum(np.arange(1, ep.agent_steps + 1) * k, ep.length) - 1
            total = np.cumsum(ep.rewards, dtype=np.int64)[ends]
            score[name] = base + np.concatenate([[0], total])
            lives[name] = np.concatenate([[start.lives], ep.lives[ends]]).astype(np.int64)
    return Takeover(
        path,
        start,
        start_screen[0],
        score,
        lives,
        np.stack(series["probs"]),
        np.array(series["loglik"]),
        np.array(series["human"]) if disc is not None else None,
        np.array(series["agent"]) if disc is not None else None,
    )


def _check_person(human: Episode, played: Episode, frame: int, frames: int) -> None:
    """The person's continuation is the recording's next ``frames`` frames (RAM, rewards,
    lives, where the game ends), or one sentence: the recording verifies up to the start but
    not after it."""
    where = f"{human.recording.path} episode {human.index} does not verify after frame {frame}"
    n = min(played.length, frames)
    for what, mine, theirs in (
        ("RAM", played.ram[:n], human.ram[frame : frame + n]),
        ("reward", played.rewards[:n], human.rewards[frame : frame + n]),
        ("lives", played.lives[:n], human.lives[frame : frame + n]),
    ):
        differs = np.flatnonzero((mine != theirs).reshape(n, -1).any(axis=1))
        if differs.size:
            raise InvadersError(
                f"{where}: the person's actions replayed from there give another {what} at "
                f"frame {frame + int(differs[0])}"
            )
    if played.length != frames:
        raise InvadersError(
            f"{where}: the person's actions replayed from there end the game at frame "
            f"{frame + played.length}, not {frame + frames}"
        )


#: ``--steps`` when ``--at`` comes without it: 128 agent steps (8.5 s of play at 15 steps a
#: second), the longer K of the matched comparison (docs/takeover.md).
TAKEOVER_STEPS = 128

VIEWER_PORT = 9876  # rerun's default: rr.spawn starts a viewer there or uses the one running


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        sock.settimeout(0.5)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _check_live_viewer_can_open() -> None:
    """A spawned viewer on Linux needs a display; without one rerun only logs connection errors."""
    if not sys.platform.startswith("linux") or _listening(VIEWER_PORT):
        return
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InvadersError(
            "there is no display for a viewer window (DISPLAY is not set); use --save OUT.rrd, "
            "--serve or --screenshot OUT.png"
        )


def _serve_until_interrupted(web_port: int, grpc_port: int, steps: int) -> None:
    """The servers live in this process: keep it alive, and say where to look."""
    recording = rr.get_data_recording()
    if recording is not None:
        recording.flush()
    host = socket.gethostname()
    grpc = f"rerun+http://{host}:{grpc_port}/proxy"
    query = urllib.parse.quote(grpc, safe=":/")  # a bare "+" would read as a space
    print(
        f"serving {steps} agent steps: open http://{host}:{web_port}/?url={query} in a browser, "
        f"or run rerun --connect {grpc} (use localhost on this machine); Ctrl-C stops",
        flush=True,
    )
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ViewerTimeout(RuntimeError):
    """The headless viewer did not answer, or its picture did not settle, in time."""


def stop_process_group(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    """Stop ``proc`` (started with ``start_new_session=True``) and everything it started.

    The ``rerun`` on PATH is a Python wrapper that runs the real viewer as its child; ending
    only the wrapper leaves that viewer running. SIGTERM goes to the whole group; whatever is
    still there after ``grace_s`` gets SIGKILL.
    """
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        deadline = time.monotonic() + grace_s
        while _group_alive(proc) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not _group_alive(proc):
            break


def _group_alive(proc: subprocess.Popen) -> bool:
    """Whether a process of ``proc``'s group still runs (zombies, which init reaps, do not)."""
    proc.poll()  # reap the leader
    try:
        os.killpg(proc.pid, 0)
    except ProcessLookupError:
        return False
    if not Path("/proc/self/stat").exists():
        return True
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, _ppid, pgid = stat.read_text().rsplit(")", 1)[1].split()[:3]
        except (OSError, ValueError):
            continue
        if int(pgid) == proc.pid and state != "Z":
            return True
    return False


def save_screenshot(
    rrd: str | Path,
    png: str | Path,
    *,
    at_step: int | None = None,
    window_size: tuple[int, int] = (1920, 1080),
    timeout_s: float = 90.0,
) -> None:
    """Render ``rrd`` in a headless rerun viewer and write the whole window to ``png``.

    The viewer opens the file with its blueprint and the time cursor at ``at_step`` on the
    ``agent_step`` timeline (the end if None), paused. It needs a Vulkan driver: a GPU's, or
    Mesa's software one (Debian ``mesa-vulkan-drivers``). A viewer loads chunks lazily after it
    opens a file, so screenshots are taken until two in a row are identical; if that takes more
    than ``timeout_s`` the error says it timed out. The viewer's whole process group is stopped
    on every way out.
    """
    from rerun.experimental import ViewerClient  # rerun 0.41's remote control, experimental

    exe = shutil.which("rerun")
    if exe is None:
        raise InvadersError("the rerun viewer executable is not on PATH (it comes with rerun-sdk)")
    png = Path(png)
    if png.exists():
        raise InvadersError(f"{png} already exists; choose another --screenshot path")
    port = _free_port()
    width, height = window_size
    with tempfile.TemporaryFile() as log:
        # Spawned by hand rather than ViewerClient.spawn to keep the viewer's log off the
        # terminal and have it for the error message.
        args = ["--headless", "--port", str(port), "--hide-welcome-screen"]
        proc = subprocess.Popen(
            [exe, *args, "--window-size", f"{width}x{height}"],
            stdout=log,
            stderr=log,
            # RUST_LOG=warn keeps the viewer's start-up notice from covering the picture.
            env={**os.environ, "RERUN_APP_ONLY": "true", "RUST_LOG": "warn"},
            start_new_session=True,  # its own process group, stopped whole below
        )
        try:
            image = _render(ViewerClient, proc, port, Path(rrd), at_step, timeout_s)
        except ViewerTimeout as exc:
            raise InvadersError(
                f"the headless rerun viewer timed out after {timeout_s:g} s ({exc}); a busy "
                "machine renders slowly: try a longer --timeout"
            ) from None
        except (RuntimeError, OSError, ConnectionError) as exc:
            log.seek(0)
            lines = [ln.strip() for ln in log.read().decode(errors="replace").splitlines()]
            panics = [
                ln.split("panicked at", 1)[1].strip(" :'") for ln in lines if "panicked at" in ln
            ]
            why = panics[0] if panics else str(exc)
            raise InvadersError(
                "the headless rerun viewer could not render a screenshot (it needs a Vulkan "
                f"driver, e.g. Debian's mesa-vulkan-drivers): {why}"
            ) from exc
        finally:
            stop_process_group(proc)
    writable_folder(png.parent)
    atomic_write(png, lambda tmp: tmp.write_bytes(image))


def _render(client_cls, proc, port: int, rrd: Path, at_step, timeout_s: float) -> bytes:
    deadline = time.monotonic() + timeout_s
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    while True:  # the viewer takes a moment to listen
        if proc.poll() is not None:
            raise RuntimeError(f"the viewer exited with status {proc.returncode}")
        try:
            client = client_cls.connect(url)
            client.get_state()
            break
        except Exception:
            if time.monotonic() > deadline:
                raise ViewerTimeout("it did not answer") from None
            time.sleep(0.2)
    client.open(str(rrd.resolve()))
    if at_step is None:
        client.set_time("agent_step", play_state="paused")
    else:
        client.set_time("agent_step", sequence=int(at_step), play_state="paused")
    previous, shots = None, 0
    while True:
        image = client.take_screenshot()
        shots += 1
        if image == previous and shots >= 3:
            return image
        if time.monotonic() > deadline:
            raise ViewerTimeout("its picture was still changing")
        previous = image
        time.sleep(0.3)


def view(
    human_file: str,
    *,
    episode: int | None = None,
    agent: str | None = None,
    hybrid: tuple[str, str] | None = None,
    lam: float = 1.0,
    rollout_file: str | None = None,
    discriminator: str | None = None,
    save: str | None = None,
    serve: bool = False,
    web_port: int = 9090,
    grpc_port: int = VIEWER_PORT,
    screenshot: str | None = None,
    at_step: int | None = None,
    screenshot_timeout_s: float = 90.0,
    max_steps: int | None = None,
    at_seconds: float | None = None,
    steps: int | None = None,
    device=None,
) -> int:
    """Open the view: live in a spawned viewer, written to ``save`` (.rrd), or served.

    ``serve`` hosts a web viewer on ``web_port`` and the data on ``grpc_port`` (for a browser
    or a ``rerun --connect`` on another machine) and keeps serving until Ctrl-C.

    The agent is a run (``agent``), the eq. 5.1 hybrid of an A2C run and a discriminator run at
    ``lam`` (``hybrid``), or a saved rollout (``rollout_file``, with either for the policy plots).
    With ``screenshot`` (a .png path) the view is rendered by a headless viewer instead, with the
    time cursor at ``at_step``; ``save`` then keeps the .rrd as well.

    With ``at_seconds`` it is a takeover instead (issue 37): the person's next ``steps`` agent
    steps (default :data:`TAKEOVER_STEPS`) and the agent's, both from the emulator state at the
    recorded agent step nearest ``at_seconds`` (:func:`takeover_view`).
    """
    if at_seconds is None and steps is not None:
        raise InvadersError("--steps K goes with --at SECONDS")
    if at_seconds is not None:
        if agent is None and hybrid is None:
            raise InvadersError(
                "--at SECONDS needs --agent RUN or --hybrid A2C_RUN DISC_RUN: the agent that "
                "continues the person's game from there"
            )
        if rollout_file is not None:
            raise InvadersError("--at plays the agent from the recorded moment; not with --rollout")
        if max_steps is not None:
            raise InvadersError("--at shows --steps K agent steps; --max-steps does not go with it")
        steps = TAKEOVER_STEPS if steps is None else steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise InvadersError(f"--steps must be a whole number of at least 1, not {steps!r}")
    if agent is None and hybrid is None and rollout_file is None:
        raise InvadersError("give --agent RUN, --hybrid A2C_RUN DISC_RUN or --rollout FILE")
    if agent and hybrid:
        raise InvadersError("give --agent or --hybrid, not both")
    if save and Path(save).exists():
        raise InvadersError(f"{save} already exists; choose another --save path")
    if screenshot and Path(screenshot).exists():
        raise InvadersError(f"{screenshot} already exists; choose another --screenshot path")
    if not (math.isfinite(screenshot_timeout_s) and screenshot_timeout_s > 0):
        raise InvadersError(
            f"--timeout must be a positive number of seconds, not {screenshot_timeout_s}"
        )
    if screenshot and serve:
        raise InvadersError("--screenshot renders offline; it does not go with --serve")
    if not (save or serve or screenshot):
        _check_live_viewer_can_open()
    device = device or torch.device("cpu")
    rec = Recording(human_file)
    if not len(rec):
        raise InvadersError(f"{human_file} has no episodes")
    human = rec.episode(episode) if episode is not None else rec.episodes[0]
    if at_seconds is not None:  # refused before a policy is loaded
        reason = human.frames_only_reason()
        if reason is not None:
            raise InvadersError(f"--at needs an episode the emulator can replay; {reason}")
        takeover_step(human, at_seconds)
    policy: Policy | None = None
    if agent:
        policy = build(agent_spec(agent, rec.env_config), device)
    elif hybrid:
        policy_ref, disc_ref = (CheckpointRef.of(run) for run in hybrid)
        policy = build(HybridSpec(policy_ref, disc_ref, lam), device)
    if policy is not None:
        require_env(f"the agent {agent or hybrid[0]}", policy.env_config, rec.env_config)
    disc = None
    if discriminator:
        disc = load_discriminator(discriminator, device, rec.env_config)
    elif isinstance(policy, HybridPolicy):
        disc = policy.discriminator  # r of eq. 5.1 is the reward shown
    elif agent:
        try:  # a GAIL run carries its discriminator
            disc = load_discriminator(agent, device, rec.env_config)
        except InvadersError:
            disc = None
    if policy is not None and disc is not None:  # both read the same observations (issue 32)
        require_observation(
            f"the discriminator {discriminator or agent}", observation_of(disc), policy.observation
        )
    with tempfile.TemporaryDirectory() as tmp:
        if at_seconds is None:
            agent_ep = _agent_episode(human, rollout_file, policy, Path(tmp))
            titles = episode_title("Human", human), episode_title("Agent", agent_ep)

            def stream() -> int:
                return stream_view(human, agent_ep, policy, disc, max_steps)
        else:
            shown = takeover_view(human, policy, disc, at_seconds, steps, Path(tmp))
            at = shown.start.moment.frame / FRAME_RATE
            titles = (
                f"{episode_title('Human', human)}, from {at:.2f} s",
                f"Agent: {policy.name}, from the same state",
            )
            if len(shown.human_loglik) < steps:
                print(
                    f"note: the recorded game ends {len(shown.human_loglik)} agent steps after "
                    f"{at:.2f} s, so the person's side shows those (--steps {steps})",
                    file=sys.stderr,
                )

            def stream() -> int:
                return shown.log() - 1  # the start, then the steps played from it

        bp = blueprint(
            policy is not None,
            *titles,
            has_discriminator=disc is not None,
            steps_per_second=FRAME_RATE / rec.env_config.frame_skip,
        )
        rr.init(APP_ID, spawn=False)
        rrd = save or (str(Path(tmp) / "view.rrd") if screenshot else None)
        if save:  # rerun reports no write errors: check the target before, the file after
            check_target(Path(save), overwrite=True)
            writable_folder(Path(save).parent)
        if rrd:
            rr.save(rrd, default_blueprint=bp)
        elif serve:
            grpc_url = rr.serve_grpc(grpc_port=grpc_port, default_blueprint=bp)
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
        else:
            rr.spawn(default_blueprint=bp)
        steps = stream()
        if serve:
            _serve_until_interrupted(web_port, grpc_port, steps)
        rr.disconnect()  # flush the .rrd (or the stream) before returning
        if save:
            check_complete(Path(save))
        if screenshot:
            save_screenshot(rrd, screenshot, at_step=at_step, timeout_s=screenshot_timeout_s)
    return steps
