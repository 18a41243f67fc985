"""Learning curves of A2C runs from their ``metrics.csv`` (issue 32: the best imitator row's
figure in docs/training.md): validation log-likelihood, game length and shaped score against
agent steps.

    python benchmarks/learning_curves.py RUN [RUN ...] --out docs/learning-curves.png \
        [--label NAME ...] [--bc-run BC_RUN] [--human-length 733,945] [--human-score -3.2,8.5]

``val_loglik`` is there when the run was trained with ``--val-every`` (the log-likelihood of
the ``--kl-to`` BC run's validation episodes, eq. 4.5); ``length`` and ``shaped_score`` are the
means of the last 20 training games (``EnvRunner.stats``: sampled actions, the training envs).
``--bc-run`` draws that BC run's best validation log-likelihood as a line, the human intervals
(criterion (b) of the held-out table) as bands. A BC run logs no games: ``benchmarks/bc_curve.py``
retrains its recipe and plays games every N updates into a ``metrics.csv`` of the same columns
(``steps`` then counts updates: ``--x-label updates``).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from collector.errors import InvadersError
from collector.outputs import atomic_write

PANELS = (
    ("val_loglik", "validation log-likelihood (nats/step)"),
    ("length", "game length (agent steps, last 20 games)"),
    ("shaped_score", "shaped score (B.1, last 20 games)"),
)
#: the panels' titles for bc_curve.py's metrics.csv, whose games are played at each point
GAME_TITLES = {"length": "game length (agent steps)", "shaped_score": "shaped score (B.1)"}


def read_curves(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Each panel's column of ``run/metrics.csv`` as (steps, value), the empty cells left out."""
    path = run / "metrics.csv"
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise InvadersError(f"cannot read {path}: {exc.strerror}") from None
    curves: dict[str, list[tuple[int, float]]] = {k: [] for k, _ in PANELS}
    for row in rows:
        for key in curves:
            value = row.get(key) or ""
            if value:
                curves[key].append((int(row["steps"]), float(value)))
    return curves


def best_val_loglik(bc_run: Path) -> float | None:
    values = [v for _, v in read_curves(bc_run)["val_loglik"]]
    return max(values) if values else None


def interval(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    low, high = (float(x) for x in text.split(","))
    return low, high


def figure(runs, labels, bc_line, bands, x_label="agent steps"):
    """The three panels; ``x_label`` "updates": a bc_curve.py metrics.csv (its games are played
    at each point, not the last 20 training games)."""
    titles = dict(PANELS) | (GAME_TITLES if x_label == "updates" else {})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), dpi=80)
    for run, label in zip(runs, labels, strict=True):
        curves = read_curves(run)
        for ax, (key, _) in zip(axes, PANELS, strict=True):
            if curves[key]:
                steps, values = zip(*curves[key], strict=True)
                ax.plot(steps, values, label=label, linewidth=1.2)
    if bc_line is not None:
        axes[0].axhline(bc_line, color="grey", linestyle="--", linewidth=1, label="BC (best)")
    for ax, band in zip(axes[1:], bands, strict=True):
        if band is not None:
            ax.axhspan(*band, color="green", alpha=0.12, label="players' 95% interval")
    for ax, (key, _) in zip(axes, PANELS, strict=True):
        ax.set_title(titles[key], fontsize=9)
        ax.set_xlabel(x_label, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    return fig


def main(argv: list[str] | None = None) -> int:
    a = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a.add_argument("runs", nargs="+", type=Path, metavar="RUN")
    a.add_argument("--out", required=True, type=Path)
    a.add_argument("--label", nargs="+", default=None, help="one per run (default: folder names)")
    a.add_argument("--bc-run", type=Path, default=None)
    a.add_argument("--human-length", default=None, metavar="LOW,HIGH")
    a.add_argument("--human-score", default=None, metavar="LOW,HIGH")
    a.add_argument(
        "--x-label",
        default="agent steps",
        help="what metrics.csv's steps count (updates: a benchmarks/bc_curve.py metrics.csv)",
    )
    args = a.parse_args(argv)
    labels = args.label or [r.name for r in args.runs]
    try:
        if len(labels) != len(args.runs):
            raise InvadersError("--label needs one name per run")
        bc_line = best_val_loglik(args.bc_run) if args.bc_run else None
        bands = (interval(args.human_length), interval(args.human_score))
        fig = figure(args.runs, labels, bc_line, bands, args.x_label)
        import matplotlib.pyplot as plt

        try:
            atomic_write(args.out, lambda tmp: fig.savefig(tmp, format="png"))
        finally:
            plt.close(fig)
    except (InvadersError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
