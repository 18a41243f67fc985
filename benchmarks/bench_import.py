"""Import speed of the public-dataset importers, and bytes per frame against the source's.

    python benchmarks/bench_import.py [--rows 1200] [--rounds 3]

Writes an Atari Grand Challenge folder and an Atari-HEAD zip in their published layouts from
real ale-py screens (random 60 Hz play), then reports, per importer:

* import frames/s (decode PNG, re-simulate and compare in ale-py, compress into HDF5), against
  two baselines run in the same process: decoding the same PNGs alone, and raw ALE stepping of
  the same frames;
* bytes per frame of the imported ``.h5`` against the source's PNG (AGC) or tar.bz2 (Atari-HEAD).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import zipfile
from pathlib import Path

import ale_py

from collector.importers import agc, atari_head
from collector.importers.common import decode_png, write_trial
from tests.human_fixtures import write_agc, write_atari_head_zip


def raw_ale_fps(rows: int) -> float:
    ale = ale_py.ALEInterface()
    ale.setLoggerMode(ale_py.LoggerMode.Error)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(ale_py.roms.get_rom_path("space_invaders"))
    ale.reset_game()
    t0 = time.perf_counter()
    for i in range(rows):
        ale.act(ale_py.Action(i % 6))
    return rows / (time.perf_counter() - t0)


def png_decode_fps(pngs: list[bytes]) -> float:
    t0 = time.perf_counter()
    for p in pngs:
        decode_png(p, "bench")
    return len(pngs) / (time.perf_counter() - t0)


def import_fps(trials, out: Path, source: str) -> tuple[float, int, int]:
    frames, size = 0, 0
    t0 = time.perf_counter()
    for t in trials:
        path = out / f"{t.name}.h5"
        path.unlink(missing_ok=True)
        frames += sum(r.frames for r in write_trial(t, path, source))
        size += path.stat().st_size
    return frames / (time.perf_counter() - t0), frames, size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1200, help="rows per source episode")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_agc(tmp / "agc", {"1": args.rows})
        write_atari_head_zip(tmp / "si.zip", {"100_S1_1_x": [args.rows]})
        pngs = [p.read_bytes() for p in sorted((tmp / "agc/screens/spaceinvaders/1").iterdir())]
        png_bytes = sum(len(p) for p in pngs)
        with zipfile.ZipFile(tmp / "si.zip") as zf:
            tar_bytes = zf.getinfo("spaceinvaders/100_S1_1_x.tar.bz2").file_size
        for name, module, source, src_bytes, what in (
            ("agc", agc, "human:agc", png_bytes, "PNG files"),
            ("atari-head", atari_head, "human:atari-head", tar_bytes, "tar.bz2"),
        ):
            path = tmp / "agc" if name == "agc" else tmp / "si.zip"
            rates, decode, ale = [], [], []
            for _ in range(args.rounds):
                rate, frames, size = import_fps(module.trials(path), tmp, source)
                rates.append(rate)
                decode.append(png_decode_fps(pngs))
                ale.append(raw_ale_fps(args.rows))
            r, d, a = (statistics.median(x) for x in (rates, decode, ale))
            print(
                f"{name}: import {r:,.0f} frames/s; PNG decode alone {d:,.0f} frames/s "
                f"(import = {r / d:.2f}x); raw ALE {a:,.0f} frames/s (import = {r / a:.3f}x)"
            )
            print(
                f"{name}: {size / frames:,.0f} bytes/frame imported vs "
                f"{src_bytes / args.rows:,.0f} bytes/frame source {what} "
                f"({size / frames / (src_bytes / args.rows):.2f}x)"
            )


if __name__ == "__main__":
    main()
