"""Import the Atari Grand Challenge dataset (Kurin et al. 2017) into recordings.

Published layout (the ``agc`` package of the atarigrandchallenge repository reads it so)::

    ROOT/trajectories/spaceinvaders/<id>.txt     line 1: metadata; line 2: the header
                                                 "frame,reward,score,terminal, action";
                                                 then one row per emulator frame (60 Hz, no
                                                 frame skip), spaces allowed around fields
    ROOT/screens/spaceinvaders/<id>/<n>.png      n = 1, 2, ...: the screen of row n - 1

Rows count from 0 and screens from 1, so row ``r`` is shown ``<r + 1>.png`` (the screen the
player saw when taking row ``r``'s action). Actions are ALE's 18-action indices. The release
was played in the browser on javatari.js, not ALE, and has no seeds and no player ids; the
replay check tells which episodes ALE reproduces anyway. Its screens are mapped to ALE's colours
(:mod:`collector.importers.palette`) unless ``keep_palette``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from collector.errors import InvadersError
from collector.importers.common import (
    FRAME_IDS,
    INT16,
    INT32,
    MAX_PNG_BYTES,
    MAX_TEXT_BYTES,
    SourceEpisode,
    Trial,
    decode_png,
)
from collector.importers.palette import PaletteMap
from collector.inputs import read_regular_file

DATASET = "Atari Grand Challenge"
GAME = "spaceinvaders"
HEADER = ["frame", "reward", "score", "terminal", "action"]
#: The range of each column, as the recording stores it (terminal is 0 or 1, actions ALE's 18).
RANGES = (FRAME_IDS, INT16, INT32, (0, 1), (0, 17))
FRAME_RATE = 60.0


def _paths(root: Path) -> tuple[Path, Path]:
    trajs, screens = root / "trajectories" / GAME, root / "screens" / GAME
    if not trajs.is_dir():
        raise InvadersError(
            f"{root} is not an Atari Grand Challenge folder: it has no trajectories/{GAME}/"
        )
    if not screens.is_dir():
        raise InvadersError(f"{root} has trajectories/{GAME}/ but no screens/{GAME}/")
    return trajs, screens


def read_trajectory(path: Path) -> tuple[str, np.ndarray]:
    """``(metadata line, int64 rows (R, 5) frame, reward, score, terminal, action)``."""
    try:
        lines = read_regular_file(path, MAX_TEXT_BYTES).decode().splitlines()
    except UnicodeDecodeError:
        raise InvadersError(f"{path} is not a text file") from None
    if len(lines) < 2:
        raise InvadersError(f"{path} is too short: a metadata line and a header come first")
    header = lines[1].replace(" ", "").split(",")
    if header != HEADER:
        raise InvadersError(
            f"{path} line 2: the header is {lines[1]!r}, not 'frame,reward,score,terminal, action'"
        )
    rows = []
    for n, line in enumerate(lines[2:], start=3):
        if not line.strip():
            continue
        fields = line.replace(" ", "").split(",")
        try:
            if len(fields) != len(HEADER):
                raise ValueError
            rows.append([int(x) for x in fields])
        except ValueError:
            raise InvadersError(
                f"{path} line {n}: {line!r} is not five integers frame,reward,score,terminal,action"
            ) from None
        for name, (lo, hi), value in zip(HEADER, RANGES, rows[-1], strict=True):
            if not lo <= value <= hi:
                if name == "terminal":
                    raise InvadersError(f"{path} line {n}: terminal must be 0 or 1, not {value}")
                raise InvadersError(f"{path} line {n}: {name} {value} is outside {lo} to {hi}")
        if rows[-1][0] != len(rows) - 1:
            raise InvadersError(
                f"{path} line {n}: frame {rows[-1][0]} where frame {len(rows) - 1} was expected"
            )
    if not rows:
        raise InvadersError(f"{path} has no rows after its header")
    return lines[0], np.array(rows, dtype=np.int64)


def _episode(traj_id: str, txt: Path, screens: Path, keep_palette: bool) -> Iterator[SourceEpisode]:
    _meta, rows = read_trajectory(txt)
    # The agc loader counts an episode's screens rather than its rows: a trajectory whose last
    # rows have no screen is cut after its last screen (a screen missing inside is an error).
    folder = screens / traj_id
    shown = len(rows)
    while shown > 0 and not (folder / f"{shown}.png").exists():
        shown -= 1
    if shown == 0:
        raise InvadersError(f"{folder} holds none of the screens of {txt}")
    cut = len(rows) - shown
    rows = rows[:shown]
    palette = None if keep_palette else PaletteMap()

    def screen(r: int) -> np.ndarray:
        png = screens / traj_id / f"{r + 1}.png"
        if not png.exists():
            raise InvadersError(f"{png} is missing: the screen of {txt} line {r + 3} (frame {r})")
        data = read_regular_file(png, MAX_PNG_BYTES)
        rgb = decode_png(data, str(png))
        return rgb if palette is None else palette(rgb)

    yield SourceEpisode(
        name=traj_id,
        full_actions=rows[:, 4],
        rewards=rows[:, 1],
        frame_ids=rows[:, 0],
        times=rows[:, 0] / FRAME_RATE,
        terminated=bool(rows[:, 3].any()),
        screen=screen,
        where=lambda r: f"{txt} line {r + 3}",
        attrs={
            "source_trajectory": traj_id,
            "source_final_score": int(rows[-1, 2]),
            "source_rows_without_screen": cut,
        },
        columns={"source_score": rows[:, 2].astype(np.int32)},
        finish=palette.attrs if palette else lambda: {"palette": "javatari.js NTSC, kept"},
    )


def trials(root: str | os.PathLike, keep_palette: bool = False) -> list[Trial]:
    """One trial per trajectory file, in id order; ``keep_palette`` keeps javatari's colours."""
    root = Path(root)
    if not root.is_dir():
        raise InvadersError(f"{root}: no such folder (expected the unpacked dataset)")
    trajs, screens = _paths(root)
    files = sorted(trajs.glob("*.txt"), key=lambda p: (len(p.stem), p.stem))
    if not files:
        raise InvadersError(f"{trajs} holds no trajectories (*.txt)")
    out = []
    for txt in files:
        traj_id = txt.stem
        head = read_regular_file(txt, MAX_TEXT_BYTES).split(b"\n", 1)[0]
        try:
            meta = head.decode().strip()
        except UnicodeDecodeError:
            raise InvadersError(f"{txt} is not a text file") from None
        out.append(
            Trial(
                name=f"agc_{GAME}_{traj_id}",
                player=f"agc-{traj_id}",  # the release has no player ids
                attrs={
                    "dataset": DATASET,
                    # the release's folder name (e.g. atari_v1): the release has no version field
                    "dataset_version": root.resolve().name,
                    "source_trajectory": traj_id,
                    "source_metadata": meta,
                    "source_path": str(txt),
                },
                episodes=lambda traj_id=traj_id, txt=txt: _episode(
                    traj_id, txt, screens, keep_palette
                ),
            )
        )
    return out
