"""Does a policy dodge where the synthetic cohort's players dodge? (issue 32)

On every recorded agent step of the chosen cohort players, the cohort's own threat test
(``collector.scripted.threat_offset`` on the RAM the step's decision read, with the player's
``dodge_width``) marks a *threat step*: an alien shot coming down in the lower half within
``dodge_width`` px of the cannon. ``dodge_direction`` gives the way the player's dodge rule
steps there (away from the shot, turned back at the ends of the player's track). Reported per
player and pooled over the players' threat steps:

- the share of threat steps;
- the players' share of actions moving that way (away: RIGHT/RIGHTFIRE or LEFT/LEFTFIRE) and
  the other way (toward), and "base": the same direction's share on the steps without a threat;
- with ``--run`` (a BC, A2C or GAIL run on object state), the probability the policy puts on
  moving away / toward on the same states, its base, and its mean log-likelihood of the
  players' actions on threat steps and on the other steps.

The run's observation kind is the one its checkpoint records. Needs the players' styles, so
only recordings of the synthetic cohort (``invaders cohort``) qualify. Results:
benchmarks/RESULTS.md, "Dodging: why the imitators die (issue 32, round 6)".
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from collector.env_config import LEFT, LEFTFIRE, RIGHT, RIGHTFIRE
from collector.errors import InvadersError
from collector.objects import episode_object_observations, require_ram, step_rams
from collector.reader import find_recordings
from collector.recording import Recording
from collector.scripted import RAM_PLAYER_X, Style, dodge_direction, threat_offset

RIGHTS, LEFTS = [RIGHT, RIGHTFIRE], [LEFT, LEFTFIRE]
#: Observations per forward pass.
BATCH = 2048


def threat_steps(rams: np.ndarray, style: Style) -> tuple[np.ndarray, np.ndarray]:
    """Per agent step (the RAM its decision read, ``(T, 128)``): whether it is a threat step,
    bool ``(T,)``, and the way the dodge rule steps there, int ``(T,)`` (+1 right, -1 left;
    0 off the threat steps)."""
    threat = np.zeros(len(rams), dtype=bool)
    way = np.zeros(len(rams), dtype=np.int64)
    for t, ram in enumerate(rams):
        offset = threat_offset(ram, style.dodge_width)
        if offset is not None:
            threat[t] = True
            way[t] = dodge_direction(offset, int(ram[RAM_PLAYER_X]), style.x_range)
    return threat, way


def delayed(threat: np.ndarray, way: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The threat as seen ``steps`` steps before (what a player with that ``reaction`` acts
    on); none before the episode's start."""
    if steps <= 0:
        return threat, way
    steps = min(steps, len(threat))
    return (
        np.concatenate([np.zeros(steps, bool), threat[: len(threat) - steps]]),
        np.concatenate([np.zeros(steps, np.int64), way[: len(way) - steps]]),
    )


def player_recordings(data: Path, players: list[str]) -> dict[str, list[Path]]:
    """Each player's cohort recordings under ``data``; refuses a player with none."""
    files, _ = find_recordings(data)
    found: dict[str, list[Path]] = {p: [] for p in players}
    for path in files:
        with Recording(path) as rec:
            if rec.player in found:
                found[rec.player].append(path)
    missing = [p for p, paths in found.items() if not paths]
    if missing:
        raise InvadersError(f"{data} holds no recording of player {', '.join(missing)}")
    return found


def cohort_style(rec, path: Path):
    """The synthetic player's style stored in ``rec`` (its threat test needs it), refused in one
    sentence for a recording of anyone else."""
    from collector.cohort import style_of  # (the emulator: not for --help)

    style = style_of(rec)
    if style is None:
        raise InvadersError(
            f"{path} stores no player style (not a synthetic cohort recording), so it "
            "has no threat steps"
        )
    return style


def measure(paths: list[Path], policy=None, reaction_delay: bool = False) -> dict[str, object]:
    """One player's row (see the module's docstring) over the recordings ``paths``."""
    threat, way, actions, probs, style = [], [], [], [], None
    for path in paths:
        with Recording(path) as rec:
            style = cohort_style(rec, path)
            if policy is not None:
                from models.policy import require_env  # (torch: only with a run)

                require_env(f"the run {policy.name}", policy.env_config, rec.env_config)
            for ep in rec:
                require_ram(ep)
                rams = step_rams(ep.reset_ram, ep.ram, rec.env_config.frame_skip)
                thr, w = threat_steps(rams, style)
                if reaction_delay:
                    thr, w = delayed(thr, w, style.reaction)
                threat.append(thr)
                way.append(w)
                actions.append(ep.agent_view().actions.astype(np.int64))
                if policy is not None:
                    obs = episode_object_observations(ep, policy.observation)
                    probs.extend(
                        policy.probabilities(obs[i : i + BATCH]) for i in range(0, len(obs), BATCH)
                    )
    thr, right = np.concatenate(threat), np.concatenate(way) > 0
    acts = np.concatenate(actions)
    row: dict[str, object] = {"steps": len(acts), "threat_steps": int(thr.sum())}
    row.update(shares(np.isin(acts, RIGHTS), np.isin(acts, LEFTS), thr, right, "players"))
    if policy is not None:
        p = np.concatenate(probs)
        row.update(shares(p[:, RIGHTS].sum(1), p[:, LEFTS].sum(1), thr, right, "run"))
        loglik = np.log(p[np.arange(len(acts)), acts])
        row["loglik_threat_sum"] = float(loglik[thr].sum())
        row["loglik_other_sum"] = float(loglik[~thr].sum())
    return row


def shares(moves_right, moves_left, threat, right, who: str) -> dict[str, float]:
    """Mean share (or probability) of moving away / toward on the threat steps, and "base":
    each threat step's away direction at its rate on the steps without a threat."""
    away = np.where(right, moves_right, moves_left)[threat]
    toward = np.where(right, moves_left, moves_right)[threat]
    base_r, base_l = mean(moves_right[~threat]), mean(moves_left[~threat])
    base = np.where(right[threat], base_r, base_l)
    return {f"{who}_away": mean(away), f"{who}_toward": mean(toward), f"{who}_base": mean(base)}


def mean(values: np.ndarray) -> float:
    """The mean, NaN of none (a player whom no shot came near)."""
    return float(np.mean(values)) if len(values) else float("nan")


def pooled(rows: dict[str, dict]) -> dict[str, object]:
    """The players pooled: shares over all their threat steps (each player's base at its own
    rates), log-likelihoods over all threat / other steps."""
    steps = sum(r["steps"] for r in rows.values())
    threatened = [r for r in rows.values() if r["threat_steps"]]
    n_thr = np.array([r["threat_steps"] for r in threatened], dtype=float)
    out: dict[str, object] = {"steps": steps, "threat_steps": int(n_thr.sum())}
    for key in next(iter(rows.values())):
        if key.endswith(("_away", "_toward", "_base")):
            values = [r[key] for r in threatened]
            out[key] = float(np.dot(values, n_thr) / n_thr.sum()) if threatened else float("nan")
        elif key.startswith("loglik_"):
            out[key] = sum(r[key] for r in rows.values())
    return out


def table(rows: dict[str, dict], run: str | None) -> str:
    head = ["players", "steps", "threat", "players: away", "toward", "base"]
    if run:
        head += [f"{run}: away", "toward", "base", "loglik threat", "other"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        other = r["steps"] - r["threat_steps"]
        cells = [name, str(r["steps"]), f"{r['threat_steps'] / r['steps']:.1%}"]
        cells += [f"{r[k]:.3f}" for k in ("players_away", "players_toward", "players_base")]
        if run:
            cells += [f"{r[k]:.3f}" for k in ("run_away", "run_toward", "run_base")]
            cells += [
                f"{r['loglik_threat_sum'] / r['threat_steps']:.3f}" if r["threat_steps"] else "-"
            ]
            cells += [f"{r['loglik_other_sum'] / other:.3f}" if other else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    a = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    a.add_argument("--data", required=True, type=Path, help="a synthetic cohort's folder")
    a.add_argument("--players", nargs="+", default=["P03", "P07", "P11"])
    a.add_argument("--run", type=Path, help="a bc, a2c or gail run on object state (optional)")
    a.add_argument(
        "--delayed",
        action="store_true",
        help="each step's threat as seen `reaction` steps before (what the player's rule read)",
    )
    args = a.parse_args(argv)
    try:
        policy = None
        if args.run is not None:
            from models.policy import load_policy

            policy = load_policy(args.run)
            if policy.observation == "pixels":
                raise InvadersError(
                    f"{args.run} reads pixels; this benchmark scores runs on object state"
                )
        found = player_recordings(args.data, list(dict.fromkeys(args.players)))
        rows = {p: measure(paths, policy, args.delayed) for p, paths in found.items()}
        if len(rows) > 1:
            rows[f"pooled ({len(rows)} players)"] = pooled(rows)
    except InvadersError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if policy is not None:
        print(f"{policy.name}: observation {policy.observation}")
    print(table(rows, policy.name if policy is not None else None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
