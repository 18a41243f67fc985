"""What the classifier two-sample test (analysis/c2st.py) costs per table row.

A row is compared with the human data: both are read as agent-step episodes (the agent view
built by re-simulating the recordings, as ``invaders evaluate`` already does for the
discriminator reward), then the test cuts clips, fits its folds and refits once per
permutation. The baseline, timed in the same process, is that re-simulation of the row's
episodes (what every row costs already); the test's own time is reported beside it as a ratio.

    python benchmarks/bench_c2st.py --human COHORT_DIR --row ROW_DIR [--permutations 100]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from analysis.c2st import C2STConfig, classifier_two_sample_test, players_of
from models.data import RecordingDataset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--human", required=True, help="human recordings (e.g. the synthetic cohort)")
    p.add_argument("--row", required=True, help="a row's rollout recordings")
    p.add_argument("--permutations", type=int, default=C2STConfig.permutations)
    p.add_argument("--repeats", type=int, default=1)
    args = p.parse_args()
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
