"""What the classifier two-sample test (analysis/c2st.py) costs per table row.

A row is compared with the human data: both are read as agent-step episodes (the agent view
built by re-simulating the recordings, as ``invaders evaluate`` already does for the
discriminator reward), then the test cuts clips, fits its folds and refits once per
permutation. The baseline, timed in the same process, is that re-simulation of the row's
episodes (what every row costs already); the test's own time is reported beside it as a ratio.

    python benchmarks/bench_c2st.py --human COHORT_DIR --row ROW_DIR [--permutations 100]

``--validate DIR`` instead records short scripted episodes into DIR (40 each of shield_shoot
with epsilon 0.05, 0.2 and 0.1; 700 frames) and runs the validation cases on three draws of
episodes per size: epsilon 0.05 against 0.2 (the planted difference) and two halves of 0.1.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from analysis.c2st import C2STConfig, classifier_two_sample_test, players_of
from collector.env import EnvConfig
from collector.scripted import record_scripted
from models.data import RecordingDataset


def validate(folder: Path, permutations: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    sets = {}
    for name, epsilon, seed in (("eps05", 0.05, 100), ("eps20", 0.2, 200), ("eps10", 0.1, 0)):
        path = folder / f"{name}.h5"
        if not path.exists():
            config = EnvConfig(max_episode_frames=700)
            record_scripted(
                "shield_shoot", str(path), episodes=40, epsilon=epsilon, seed=seed,
                config=config, store_frames=False,
            )  # fmt: skip
        sets[name] = RecordingDataset(path, val_fraction=0.0, cache_dir=folder / "cache")
    cfg = C2STConfig(permutations=permutations)
    cases = [("planted", n) for n in (5, 6, 8, 10, 20, 40)] + [("halves", n) for n in (5, 10, 20)]
    for case, n in cases:
        for draw in range(3):
            pick = np.random.default_rng(draw).permutation(40)
            if case == "planted":
                a = [sets["eps05"].all.episodes[i] for i in pick[:n]]
                b = [sets["eps20"].all.episodes[i] for i in pick[:n]]
            else:
                a = [sets["eps10"].all.episodes[i] for i in pick[:n]]
                b = [sets["eps10"].all.episodes[i] for i in pick[n : 2 * n]]
            r = classifier_two_sample_test(a, b, config=cfg)
            row = {"case": case, "episodes_a_side": n, "draw": draw, "clips": r.clips}
            row |= {"accuracy": round(r.accuracy, 3), "p": round(r.p, 3)}
            row["interval"] = [round(r.accuracy_low, 3), round(r.accuracy_high, 3)]
            print(json.dumps(row), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--human", help="human recordings (e.g. the synthetic cohort)")
    p.add_argument("--row", help="a row's rollout recordings")
    p.add_argument("--validate", metavar="DIR", help="run the validation cases in DIR instead")
    p.add_argument("--permutations", type=int, default=C2STConfig.permutations)
    p.add_argument("--repeats", type=int, default=1)
    args = p.parse_args()
    if args.validate:
        validate(Path(args.validate), args.permutations)
        return
    if not (args.human and args.row):
        p.error("--human and --row are required (or --validate DIR)")
    human = RecordingDataset(args.human, val_fraction=0.0, progress=True)  # cached views
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        row = RecordingDataset(args.row, val_fraction=0.0, cache_dir=Path(tmp))
        view_s = time.perf_counter() - t
        cfg = C2STConfig(permutations=args.permutations)
        for _ in range(args.repeats):
            r = classifier_two_sample_test(
                human.all.episodes,
                row.all.episodes,
                groups_a=players_of(human),
                names=("human", "row"),
                config=cfg,
            )
            print(
                json.dumps(
                    {
                        "human_episodes": len(human.all.episodes),
                        "human_players": len(set(players_of(human))),
                        "row_episodes": len(row.all.episodes),
                        "row_steps": len(row.all),
                        "row_view_s": round(view_s, 2),
                        "c2st_s": round(r.seconds, 2),
                        "c2st_over_row_view": round(r.seconds / view_s, 2),
                        "clips": r.clips,
                        "permutations": r.permutations,
                        "accuracy": round(r.accuracy, 3),
                        "interval": [round(r.accuracy_low, 3), round(r.accuracy_high, 3)],
                        "p": round(r.p, 4),
                    }
                ),
                flush=True,
            )
        del row


if __name__ == "__main__":
    main()
