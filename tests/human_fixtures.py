"""Small copies of the public human datasets in their published layouts, made from real ale-py
screens (so the importers' replay check has a matching case), for tests and the benchmark."""

from __future__ import annotations

import io
import tarfile
import zipfile
from pathlib import Path

import ale_py
import numpy as np
from ale_py import roms

from collector.importers.common import encode_png
from collector.importers.palette import ALE_RGB, javatari_rgb


def emulate(rows: int, seed: int = 0) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Play ``rows`` frames of random full-set actions in ALE (frame skip 1, sticky 0).

    Returns ``(actions (R,), screens, rewards (R,))`` with ``screens[r]`` the screen shown on
    row r (``screens[0]`` right after reset).
    """
    ale = ale_py.ALEInterface()
    ale.setLoggerMode(ale_py.LoggerMode.Error)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.setInt("frame_skip", 1)
    ale.loadROM(roms.get_rom_path("space_invaders"))
    ale.reset_game()
    rng = np.random.default_rng(seed)
    # hold each action a random 1-8 frames, as a person at 60 Hz does
    actions = np.repeat(rng.integers(0, 18, size=rows), rng.integers(1, 9, size=rows))[:rows]
    screens, rewards = [], np.zeros(rows, np.int64)
    for r in range(rows):
        screens.append(ale.getScreenRGB().copy())
        rewards[r] = ale.act(ale_py.Action(int(actions[r])))
    return actions, screens, rewards


def as_javatari(screen: np.ndarray) -> np.ndarray:
    """An ALE screen in the colours javatari.js shows for the same TIA registers (as the AGC's
    screenshots hold them)."""
    out = screen.copy()
    for register, ale in ALE_RGB.items():
        out[np.all(screen == ale, axis=-1)] = javatari_rgb(register)
    return out


def write_agc(
    root: Path,
    trajectories: dict[str, int],
    tamper: dict[str, int] | None = None,
    palette: str = "javatari",
):
    """AGC layout under ``root``: ``{id: rows}``; ``tamper[id] = r`` alters row r's screen.
    Screens are in javatari.js's colours, as the release's are (``palette="ale"``: ALE's)."""
    tdir = root / "trajectories" / "spaceinvaders"
    tdir.mkdir(parents=True)
    for k, (traj_id, rows) in enumerate(trajectories.items()):
        actions, screens, rewards = emulate(rows, seed=k)
        if palette == "javatari":
            screens = [as_javatari(s) for s in screens]
        if tamper and traj_id in tamper:
            screens[tamper[traj_id]] = screens[tamper[traj_id]].copy()
            screens[tamper[traj_id]][100:104, 50:54] = (200, 72, 72)
        sdir = root / "screens" / "spaceinvaders" / traj_id
        sdir.mkdir(parents=True)
        score = np.cumsum(rewards)
        lines = [f"id: {traj_id}, game: spaceinvaders", "frame,reward,score,terminal, action"]
        for r in range(rows):
            terminal = int(r == rows - 1)
            lines.append(f"{r}, {rewards[r]}, {score[r]}, {terminal}, {actions[r]}")
            (sdir / f"{r + 1}.png").write_bytes(encode_png(screens[r]))
        (tdir / f"{traj_id}.txt").write_text("\n".join(lines) + "\n")


def write_atari_head_zip(path: Path, trials: dict[str, list[int]], load_trial: set[str] = ()):
    """Atari-HEAD layout in a zip: ``{trial_name: [rows of each episode]}``.

    A trial in ``load_trial`` starts from a saved state: its rows begin 100 frames into a game.
    """
    meta = ["GameName,trial_id,subject_id,load_trial,highest_score,total_frame"]
    with zipfile.ZipFile(path, "w") as zf:
        for k, (name, episode_rows) in enumerate(trials.items()):
            trial_id = int(name.split("_")[0])
            tar_bytes = io.BytesIO()
            lines = [
                "frame_id,episode_id,score,duration(ms),unclipped_reward,action,gaze_positions"
            ]
            n = 0
            rng = np.random.default_rng(k)
            with tarfile.open(fileobj=tar_bytes, mode="w:bz2") as tar:
                for e, rows in enumerate(episode_rows):
                    skip = 100 if name in load_trial else 0
                    actions, screens, rewards = emulate(rows + skip, seed=10 * k + e)
                    actions, screens, rewards = actions[skip:], screens[skip:], rewards[skip:]
                    score = np.concatenate([[0], np.cumsum(rewards)[:-1]])
                    for r in range(rows):
                        n += 1
                        frame_id = f"XY_{trial_id}00_{n}"
                        png = encode_png(screens[r])
                        info = tarfile.TarInfo(f"{name}/{frame_id}.png")
                        info.size = len(png)
                        tar.addfile(info, io.BytesIO(png))
                        gaze = rng.uniform(0, 160, size=2 * int(rng.integers(0, 4)))
                        gaze_text = ",".join(f"{g:.2f}" for g in gaze) or "null"
                        duration = "null" if r == 3 else str(int(rng.integers(30, 300)))
                        lines.append(
                            f"{frame_id},{e},{score[r]},{duration},{rewards[r]},"
                            f"{actions[r]},{gaze_text}"
                        )
            zf.writestr(f"spaceinvaders/{name}.tar.bz2", tar_bytes.getvalue())
            zf.writestr(f"spaceinvaders/{name}.txt", "\n".join(lines) + "\n")
            load = "1" if name in load_trial else "0"
            meta.append(f"spaceinvaders,{trial_id},S{trial_id},{load},0,{n}")
        zf.writestr("meta_data.csv", "\n".join(meta) + "\n")
