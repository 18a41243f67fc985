"""``invaders evaluate``: the thesis's comparison table (appendix A, Table A.1) and the plots of
figures 5.5-5.10, from human recordings and trained agents.

For each agent (and each lambda of a hybrid sweep) it records ``episodes`` rollouts (see
:mod:`analysis.rollout`) and computes the chapter 4 statistics against the human data with the
functions of :mod:`analysis.statistics`, so every number in the table can be recomputed from the
saved rollout recordings. The human data itself is a row too (compared with itself). A sweep
reuses one A2C policy and one discriminator; only lambda changes.

``evaluate.json`` in the results folder records the arguments and the sha256 of every
checkpoint and recording used. An interrupted evaluation resumes from it (``--resume``): rows
whose rollouts are complete are read back, not played again, and since a rollout is a function
of the policy and the seed, the resumed table equals an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from analysis import statistics as st
from analysis.rollout import rollout, safe_name
from collector.env_pool import EnvWorkers
from collector.errors import InvadersError
from collector.outputs import writable_folder
from collector.recording import Recording
from models.common import file_sha256, format_duration
from models.data import RecordingDataset, Split
from models.networks import Discriminator, discriminator_reward
from models.policy import HybridPolicy, Policy, load_discriminator, load_policy

COLUMNS = [
    "name",
    "lam",
    "policy_likelihood",
    "reward_score",
    "episode_score",
    "length_score",
    "discriminator_reward",
    "action_pair_kl",
    "action_kl",
    "score_mean",
    "score_std",
    "shaped_score_mean",
    "shaped_score_std",
    "length_mean",
    "length_std",
    "episodes",
]
TITLES = {
    "policy_likelihood": "Policy likelihood (eq. 4.5)",
    "discriminator_reward": "Discriminator reward (eq. 4.4)",
    "episode_score": "Episode score (mean raw)",
    "reward_score": "Reward Z-score (eq. 4.1)",
    "action_pair_kl": "Action pair KL-div (4.2.4)",
    "length_score": "Length Z-score (eq. 4.2)",
}


@dataclass
class Row:
    name: str
    lam: float | None
    policy_likelihood: float | None
    reward_score: float
    episode_score: float
    length_score: float
    discriminator_reward: float | None
    action_pair_kl: float
    action_kl: float
    score_mean: float
    score_std: float
    shaped_score_mean: float
    shaped_score_std: float
    length_mean: float
    length_std: float
    episodes: int


def summaries(paths: list[Path]) -> list[st.EpisodeSummary]:
    out = []
    for p in paths:
        with Recording(p) as rec:
            out += [st.summarise(e) for e in rec if e.agent_steps > 0]
    return out


@torch.inference_mode()
def per_episode(split: Split, fn, batch: int = 256) -> list[np.ndarray]:
    """``fn(obs, actions) -> (B,)`` over every step of every episode of a split."""
    out = []
    for ep in split.episodes:
        values = []
        for start in range(0, len(ep), batch):
            idx = np.arange(start, min(start + batch, len(ep)))
            values.append(np.asarray(fn(ep.observations(idx), ep.actions[idx])))
        out.append(np.concatenate(values) if values else np.zeros(0))
    return out


def disc_reward_fn(disc: Discriminator, device: torch.device):
    def fn(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        logits = disc(torch.from_numpy(obs).to(device), torch.from_numpy(actions).to(device))
        return discriminator_reward(logits).double().cpu().numpy()  # -ln(1 - D)

    return fn


def make_row(
    name: str,
    lam: float | None,
    cand: list[st.EpisodeSummary],
    human: list[st.EpisodeSummary],
    loglik: list[np.ndarray] | None,
    disc_rewards: list[np.ndarray] | None,
) -> Row:
    m = st.moments(cand)
    return Row(
        name=name,
        lam=lam,
        policy_likelihood=st.log_policy_likelihood(loglik) if loglik else None,
        reward_score=st.reward_score(cand, human),
        episode_score=m["score_mean"],
        length_score=st.length_score(cand, human),
        discriminator_reward=st.discriminator_reward_score(disc_rewards) if disc_rewards else None,
        action_pair_kl=st.action_pair_kl(cand, human),
        action_kl=st.action_kl(cand, human),
        episodes=len(cand),
        **m,
    )


def parse_lambdas(text: str) -> list[float]:
    """``start:stop:count`` (inclusive, like the thesis's 0:2:51) or a comma-separated list."""
    try:
        if ":" in text:
            start, stop, count = text.split(":")
            return [float(x) for x in np.linspace(float(start), float(stop), int(count))]
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise InvadersError(f"--lambdas must be START:STOP:COUNT or a list, not {text!r}") from None


MANIFEST = "evaluate.json"
MANIFEST_VERSION = 1


def _checkpoint_file(run: str) -> Path:
    p = Path(run)
    return p / "checkpoint.pt" if p.is_dir() else p


def load_manifest(out: str | Path) -> dict:
    """What an evaluation in ``out`` was started with (for ``--resume``): ``args`` (the
    arguments) and ``inputs`` (the sha256 of each checkpoint and recording, by path)."""
    path = Path(out) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
        if manifest.get("version") != MANIFEST_VERSION or not all(
            isinstance(manifest.get(k), dict) for k in ("args", "inputs")
        ):
            raise ValueError
        return manifest
    except FileNotFoundError:
        raise InvadersError(f"cannot resume: {path} does not exist") from None
    except (ValueError, KeyError, TypeError):
        raise InvadersError(f"cannot resume: {path} is not an evaluation manifest") from None


def _complete_rollouts(folder: Path, episodes: int) -> list[Path] | None:
    """The recordings of a finished row's rollouts, or None if the row must be played."""
    paths = sorted(folder.glob("*.h5"))
    if not paths or any(folder.glob("*.journal")):
        return None
    total = 0
    try:
        for p in paths:
            with Recording(p) as rec:
                total += len(rec)
    except InvadersError:
        return None
    return paths if total == episodes else None


def evaluate(
    data: list[str],
    out: str | Path,
    *,
    agents: list[str] = (),
    compare: list[str] = (),
    hybrid: tuple[str, str] | None = None,
    lambdas: list[float] = (),
    discriminator: str | None = None,
    episodes: int = 10,
    num_envs: int = 8,
    seed: int = 0,
    players: list[str] | None = None,
    sources: list[str] | None = None,
    device: torch.device | None = None,
    overwrite: bool = False,
    resume: bool = False,
    workers: int = 1,
) -> list[Row]:
    """Write ``table.csv``, ``table.md``, ``plots/*.png`` and ``rollouts/`` under ``out``.

    With ``resume`` the arguments must be those in ``out/evaluate.json`` (see
    :func:`load_manifest`); rows whose rollouts are complete are read back. ``players`` and
    ``sources`` select the human data within ``data`` (as for training). ``workers`` > 1
    steps the rollouts' envs in that many processes (the results are the same).
    """
    device = device or torch.device("cpu")
    out = Path(out)
    before = load_manifest(out) if resume else None  # a clear error if there is nothing
    if before is None and out.exists() and any(out.iterdir()) and not overwrite:
        raise InvadersError(
            f"{out} already holds results; pass --resume to finish them or --overwrite to "
            "replace them"
        )
    human_data = RecordingDataset(
        data, val_fraction=0.0, players=players, sources=sources, progress=True
    )
    config = human_data.env_config
    human_files = [Path(f["path"]) for f in human_data.files]

    def absolute(paths) -> list[str]:  # so that --resume works from any folder
        return [str(Path(x).resolve()) for x in paths]

    args = {
        "data": absolute(data),
        "agents": absolute(agents),
        "compare": absolute(compare),
        "hybrid": absolute(hybrid) if hybrid else None,
        "lambdas": [float(x) for x in lambdas],
        "discriminator": absolute([discriminator])[0] if discriminator else None,
        "episodes": int(episodes),
        "num_envs": int(num_envs),
        "seed": int(seed),
        "players": list(players) if players else None,
        "sources": list(sources) if sources else None,
    }
    # Everything is loaded before anything is written, so bad input leaves ``out`` untouched.
    disc = None
    if hybrid or discriminator:
        disc = load_discriminator(discriminator or hybrid[1], device, config)
    disc_fn = disc_reward_fn(disc, device) if disc is not None else None
    agent_policies = [load_policy(agent, device, config) for agent in agents]
    hybrid_policy = (
        HybridPolicy(load_policy(hybrid[0], device, config), disc, 0.0) if hybrid else None
    )
    others = [RecordingDataset(path, val_fraction=0.0) for path in compare]
    for path, other in zip(compare, others, strict=True):
        if other.env_config != config:
            raise InvadersError(
                f"{path} was recorded with another environment config than the human data"
            )
    runs = [*agents, *(hybrid or ()), *([discriminator] if discriminator else [])]
    inputs = {str(_checkpoint_file(r).resolve()): file_sha256(_checkpoint_file(r)) for r in runs}
    inputs.update({str(Path(f["path"]).resolve()): f["sha256"] for f in human_data.files})
    if before is not None:
        if before["args"] != args:
            raise InvadersError(f"cannot resume: the arguments differ from {out / MANIFEST}")
        changed = [k for k, v in before["inputs"].items() if inputs.get(k) != v]
        if changed:
            raise InvadersError(
                f"cannot resume: {changed[0]} has changed since the evaluation began"
            )
    else:
        writable_folder(out)
        manifest = {"version": MANIFEST_VERSION, "args": args, "inputs": inputs}
        (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    human = summaries(human_files)
    total_rows = 1 + len(agents) + len(compare) + len(lambdas)
    t0 = time.perf_counter()
    played = 0  # rows whose rollouts were played in this process, for the ETA

    def report(row: Row, resumed: bool = False) -> None:
        done = len(rows) + 1
        elapsed = time.perf_counter() - t0
        to_play = total_rows - done
        eta = f"ETA {format_duration(elapsed / played * to_play)}" if played and to_play else ""
        how = "read back" if resumed else f"{format_duration(elapsed)} elapsed"
        print(
            f"row {done}/{total_rows} {row.name}: score {row.score_mean:.1f}, length "
            f"{row.length_mean:.0f} steps ({how}) {eta}".rstrip(),
            file=sys.stderr,
            flush=True,
        )

    def candidate(policy: Policy, name: str, lam: float | None, loglik=None) -> Row:
        nonlocal played
        folder = out / "rollouts" / safe_name(name)
        paths = _complete_rollouts(folder, episodes) if resume else None
        resumed = paths is not None
        if paths is None:
            paths = rollout(
                policy,
                folder,
                episodes=episodes,
                num_envs=num_envs,
                seed=seed,
                config=config,
                name=name,
                overwrite=overwrite or resume,  # a resumed row's partial files are replaced
                progress=True,
                workers=pool,
            )
            played += 1
        cand = summaries(paths)
        if loglik is None:
            loglik = per_episode(human_data.train, policy.log_likelihood)
        rewards = None
        if disc_fn is not None:
            steps = RecordingDataset(folder, val_fraction=0.0)
            rewards = per_episode(steps.train, disc_fn)
        row = make_row(name, lam, cand, human, loglik, rewards)
        report(row, resumed)
        return row

    rows: list[Row] = []
    # One pool of env workers for every row; nullcontext() steps the envs in this process.
    pool_context = EnvWorkers(workers) if workers > 1 else contextlib.nullcontext()
    with pool_context as pool:
        human_reward = per_episode(human_data.train, disc_fn) if disc_fn else None
        rows.append(make_row("human", None, human, human, None, human_reward))
        for agent, policy in zip(agents, agent_policies, strict=True):
            rows.append(candidate(policy, Path(agent).name, None))
        for path, other in zip(compare, others, strict=True):
            # existing recordings as rows: scripted players, saved rollouts, other people
            rewards = per_episode(other.train, disc_fn) if disc_fn else None
            files = [Path(f["path"]) for f in other.files]
            rows.append(make_row(Path(path).stem, None, summaries(files), human, None, rewards))
        if hybrid_policy is not None:
            # pi(.|s) and r(s, .) on the human data do not depend on lambda: compute them once,
            # then each lambda's likelihood (eq. 4.5 of eq. 5.1) is arithmetic.
            parts = per_episode(human_data.train, _pi_and_r(hybrid_policy))
            for lam in lambdas:
                hybrid_policy.lam = lam  # the sweep reuses one A2C and one discriminator
                loglik = [_hybrid_loglik(x, lam) for x in parts]
                rows.append(candidate(hybrid_policy, f"hybrid_lam_{lam:.3f}", lam, loglik))
    write_table(rows, out)
    if hybrid and len(lambdas) > 1:
        write_plots(rows, out / "plots")
    return rows


def _pi_and_r(hybrid: HybridPolicy):
    """Per step: ``[pi(a_j|s), r(s, a_j), one-hot(a)]`` for the human's step, ``(B, 18)``."""

    def fn(obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        t = torch.from_numpy(obs).to(hybrid.device)
        pi = hybrid.policy.probabilities_t(t).double().cpu().numpy()
        r = discriminator_reward(hybrid.discriminator.all_actions(t)).double().cpu().numpy()
        onehot = np.eye(pi.shape[1])[actions]
        return np.concatenate([pi, r, onehot], axis=1)

    return fn


def _hybrid_loglik(parts: np.ndarray, lam: float) -> np.ndarray:
    """``ln pi_lambda(a|s)`` (eq. 5.1) from the output of :func:`_pi_and_r`."""
    n = parts.shape[1] // 3
    pi, r, onehot = parts[:, :n], parts[:, n : 2 * n], parts[:, 2 * n :]
    w = lam * pi + r
    return np.log((w * onehot).sum(axis=1) / w.sum(axis=1))


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}" if math.isfinite(v) else str(v)
    return str(v)


def write_table(rows: list[Row], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for r in rows:
            d = asdict(r)
            w.writerow([_cell(d[c]) for c in COLUMNS])
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        d = asdict(r)
        lines.append("| " + " | ".join(_cell(d[c]) for c in COLUMNS) + " |")
    note = (
        "\nReward and length scores are Z-scores (divided by the human standard deviation; "
        "`analysis.statistics` documents the printed-variance variant). KLs are "
        "D_KL(human || agent) with 0.5 pseudo-counts per cell. Episode lengths are agent "
        "steps.\n"
    )
    (out / "table.md").write_text("\n".join(lines) + "\n" + note)


def write_plots(rows: list[Row], folder: Path) -> list[Path]:
    """Figures 5.5-5.10: each statistic against lambda, with the human and agent rows as
    reference lines; one PNG per statistic, and ``sweep.png`` with all six."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    sweep = [r for r in rows if r.lam is not None]
    refs = [r for r in rows if r.lam is None]
    keys = [k for k in TITLES if all(getattr(r, k) is not None for r in sweep)]

    def draw(ax, key: str) -> None:
        lams, ys = [r.lam for r in sweep], [getattr(r, key) for r in sweep]
        ax.plot(lams, ys, "o-", ms=3, label="hybrid")
        for i, r in enumerate(refs):  # one colour per reference row in every panel
            y = getattr(r, key)
            if y is not None:
                ax.axhline(y, linestyle="--", color=f"C{i + 1}", label=r.name)
        ax.set_xlabel("lambda")
        ax.set_title(TITLES[key])
        ax.legend(fontsize=8)

    written = []
    for key in keys:
        fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
        draw(ax, key)
        fig.tight_layout()
        fig.savefig(folder / f"{key}.png")
        plt.close(fig)
        written.append(folder / f"{key}.png")
    if keys:
        cols = min(3, len(keys))
        nrows = -(-len(keys) // cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(5 * cols, 3.6 * nrows), dpi=100)
        for ax, key in zip(np.ravel(axes), keys, strict=False):
            draw(ax, key)
        for ax in np.ravel(axes)[len(keys) :]:
            ax.set_visible(False)
        fig.tight_layout()
        fig.savefig(folder / "sweep.png")
        plt.close(fig)
        written.append(folder / "sweep.png")
    return written
