"""What ``invaders evaluate`` is asked to do, as one typed, frozen config (torch-free, so that
``invaders evaluate --help`` is built from it without loading torch).

Every field is one flag (:func:`collector.settings.add_flags`); its type, default and range are
stated once, here. The manifest ``evaluate.json`` stores these fields, and ``--resume`` rebuilds
the plan from it: a flag given on resume must equal the saved value (the refusal names it).
How an evaluation runs (``--workers``, ``--lambda-batch``, ``--device``, ``--cluster``,
``--episodes-per-task``) is not part of the plan and may change on resume: the tables are the
same either way.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from collector.errors import InvadersError
from collector.settings import Settings, check_number, flag_name, option
from models.configs import hybrid_name

#: the built-in reference row of ``--agent`` (:class:`models.policy.UniformSpec`)
UNIFORM = "uniform"
#: ``--agent scripted:NAME[:EPSILON]`` and ``--agent cohort:PLAYER``: generating policies as rows
SCRIPTED_PREFIX, COHORT_PREFIX = "scripted:", "cohort:"
#: the random splits of the held-out episodes behind the ``human-null`` row (``--null-draws``)
DEFAULT_NULL_DRAWS = 20
#: the thesis's sweep (0:2:51), the default of ``--lambdas`` with ``--hybrid``
THESIS_LAMBDAS = "0:2:51"
#: the override of :func:`models.policy.require_env` (the table records what it allowed)
ALLOW_OTHER_ENV = "--allow-other-env"
#: hybrid rows played together (each with its own ``--envs`` emulators); the results are the same
DEFAULT_LAMBDA_BATCH = 8
#: 3: each rollout episode has its own action stream (older rollouts are other episodes)
MANIFEST_VERSION = 3


def parse_lambdas(text: str) -> list[float]:
    """``start:stop:count`` (inclusive, like the thesis's 0:2:51) or a comma-separated list."""
    try:
        if ":" in text:
            start, stop, count = text.split(":")
            n = int(count)
            check_number(n, f"--lambdas {text}: the count", minimum=1)
            import numpy as np

            return [float(x) for x in np.linspace(float(start), float(stop), n)]
        return [float(x) for x in text.split(",")]
    except ValueError:
        raise InvadersError(f"--lambdas must be START:STOP:COUNT or a list, not {text!r}") from None


def parse_matched(text: str) -> str:
    """``--matched N:K`` (``N`` starts, ``K`` agent steps, whole numbers of at least 1) as
    ``"N:K"``; anything else in one sentence."""
    parts = str(text).split(":")
    ok = len(parts) == 2 and all(p.strip().isdigit() for p in parts)
    if not ok or min(int(p) for p in parts) < 1:
        raise InvadersError(
            "--matched must be N:K, the starts and the agent steps from each (whole numbers of "
            f"at least 1, e.g. 200:32), not {text!r}"
        )
    return f"{int(parts[0])}:{int(parts[1])}"


def matched_numbers(text: str) -> tuple[int, int]:
    """``(N, K)`` of ``--matched N:K``."""
    n, k = parse_matched(text).split(":")
    return int(n), int(k)


def check_lambdas(values: list[float], what: str = "the lambdas") -> list[float]:
    """Refuse a lambda that is not a finite number >= 0, and two that name the same row."""
    for lam in values:
        if not math.isfinite(lam) or lam < 0:
            raise InvadersError(f"{what}: each lambda must be a finite number >= 0")
    names = [hybrid_name(lam) for lam in values]
    repeated = next((n for i, n in enumerate(names) if n in names[:i]), None)
    if repeated is not None:
        raise InvadersError(f"{what} gives the row {repeated} twice; list each lambda once")
    return values


def builtin_agent(text: str) -> tuple | None:
    """What ``--agent TEXT`` names when it is not a run: ``("uniform",)``,
    ``("scripted", NAME, EPSILON)`` or ``("cohort", PLAYER)``; None for a run folder or
    checkpoint (write ``./scripted:x`` for a folder of such a name). A bad name or epsilon is
    one clear sentence."""
    if text == UNIFORM:
        return (UNIFORM,)
    if text.startswith(SCRIPTED_PREFIX):
        from collector.scripted import make_policy

        name, _, eps = text[len(SCRIPTED_PREFIX) :].partition(":")
        try:
            epsilon = float(eps) if eps else 0.0
        except ValueError:
            epsilon = math.nan
        if not math.isfinite(epsilon) or not 0.0 <= epsilon <= 1.0:
            raise InvadersError(
                f"--agent {text}: the epsilon after the name must be a number from 0 to 1, "
                f"not {eps!r}"
            )
        make_policy(name, epsilon)  # an unknown name: one sentence naming the choices
        return ("scripted", name, epsilon)
    if text.startswith(COHORT_PREFIX):
        from analysis.rollout import cohort_participant

        player = text[len(COHORT_PREFIX) :]
        cohort_participant(player)
        return ("cohort", player)
    return None


def _absolute(paths) -> list[str]:  # so that --resume works from any folder
    return [str(Path(x).resolve()) for x in paths]


@dataclass(frozen=True)
class EvaluationPlan(Settings):
    """The arguments of ``invaders evaluate``, checked, with absolute paths (see the module
    docstring). Build it with :meth:`make`, which normalises what the flags give."""

    data: list[str] = option([], "human recordings (files/folders)", metavar="PATH", flag="--data")
    agents: list[str] = option(
        [],
        "an a2c, bc or gail run; uniform (the built-in uniform random policy, a reference "
        "row); scripted:NAME[:EPSILON] (a scripted player, e.g. scripted:shield_shoot:0.05); "
        "cohort:PLAYER (a synthetic cohort participant's own scripted style, e.g. cohort:P05: "
        "the generating policy of that player's recordings). Repeat for several",
        flag="--agent",
        action="append",
        metavar="RUN",
    )
    compare: list[str] = option(
        [],
        "existing recordings as a row (e.g. a scripted session); repeatable",
        action="append",
        metavar="RECORDINGS",
    )
    hybrid: list[str] | None = option(
        None,
        "sweep the eq. 5.1 hybrid of these runs over --lambdas. POLICY_RUN is an a2c run as in "
        "the thesis (5.4), or any bc or gail run; DISC_RUN is a discriminator run, or a gail run "
        "(its own discriminator)",
        nargs=2,
        metavar=("POLICY_RUN", "DISC_RUN"),
    )
    lambdas: list[float] = option(
        [],
        f"START:STOP:COUNT or a list (default {THESIS_LAMBDAS}, the thesis's, with --hybrid)",
        type=parse_lambdas,
        nargs=None,
        metavar="LAMBDAS",
    )
    discriminator: str | None = option(
        None, "discriminator for the discriminator reward (default: the hybrid's)", metavar="RUN"
    )
    episodes: int = option(10, "rollouts per row", minimum=1)
    num_envs: int = option(8, "envs played at once", minimum=1, flag="--envs")
    seed: int = option(0, "seed of the first rollout episode", minimum=0)
    players: list[str] | None = option(
        None, "only these players' recordings", flag="--player", metavar="PLAYER"
    )
    holdout_players: list[str] | None = option(
        None,
        "score only these players' recordings, players the rows' runs left out of training "
        "(train --exclude-player); the table's in_sample column says for each row whether any "
        "component saw them",
        metavar="PLAYER",
    )
    reference_players: list[str] | None = option(
        None,
        "NOT from the thesis: the players of --data whose recordings make the human-reference "
        "row, compared with the scored players like any row (default with --holdout-players: "
        "every other player in --data; without it, the scored players are the other players "
        "of --data, or --player's)",
        metavar="PLAYER",
    )
    null_draws: int = option(
        DEFAULT_NULL_DRAWS,
        "NOT from the thesis: with --holdout-players or --reference-players, random splits of "
        "the scored episodes in two behind the human-null row (its c2st mean, sd and 95th "
        "percentile); 0: no human-null row",
        minimum=2,
        also=(0,),
        metavar="K",
    )
    sources: list[str] | None = option(
        None,
        "only these sources in --data, e.g. human (a folder may also hold scripted ones)",
        flag="--source",
        metavar="SOURCE",
    )
    bootstrap: int = option(
        1000,
        "resamples for the 95%% intervals and tests (0: none; else at least 100)",
        minimum=100,
        also=(0,),
    )
    judgements: list[str] = option([], "judge answers files", metavar="FILES")
    allow_other_env: bool = option(
        False,
        "compare agents trained in another environment (other sticky actions or episode "
        "length) than the human data; table.md says which were",
        action="store_true",
    )
    c2st: bool = option(
        True,
        "NOT from the thesis: a classifier two-sample test per row (analysis.c2st): can a "
        "classifier tell the row's clips from the human data's? c2st_accuracy 0.5: it cannot",
        absent=False,
    )
    hybrid_temperature: float = option(
        1.0,
        "NOT from the thesis: the hybrid rows' r = -ln(1 - sigmoid(logit / T)) (1 is the "
        "thesis's r; rows are then named hybrid_lam_X_T_T). The discriminator-reward "
        "statistic stays the thesis's r",
        above=0.0,
        metavar="T",
    )

    per_player: list[str] | None = option(
        None,
        "NOT from the thesis: per-player imitators, each a bc or gail run trained on one player "
        "(train --player P --val-per-player) or an a2c run with --kl-to such a bc run (its "
        "player): each is compared with its player's held-out "
        "episodes and with the --agent rows (the pooled imitators) on the same episodes, in "
        "per_player.md and players/<P>/table.md",
        nargs="+",
        metavar="RUN",
    )
    identifier: str | None = option(
        None,
        "with --per-player: an identify train run; the share of each row's clips it "
        "attributes to the player (the attribution test)",
        metavar="RUN",
    )
    matched: str | None = option(
        None,
        "NOT from the thesis (issue 37): each row's policy continues the scored people's games "
        "for K agent steps from N recorded moments (the same for every row), and the table "
        "gains matched columns against the people's own next K steps from the same starts "
        "(docs/takeover.md)",
        type=parse_matched,
        metavar="N:K",
    )

    def check(self) -> None:
        check_lambdas(self.lambdas)
        if self.matched is not None:
            parse_matched(self.matched)

    @classmethod
    def make(cls, **given: Any) -> EvaluationPlan:
        """The plan of these fields (as the flags give them), checked; paths made absolute,
        and the thesis's lambdas where a hybrid is swept without ``lambdas``."""
        values = {**given}
        if not values.get("data"):
            raise InvadersError("give the human recordings with --data")
        for key in ("data", "compare", "judgements"):
            values[key] = _absolute(values.get(key) or [])
        # uniform, scripted:... and cohort:... are built-in rows, not paths
        agents = given.get("agents") or []
        values["agents"] = [a if builtin_agent(a) else _absolute([a])[0] for a in agents]
        if values.get("hybrid"):
            values["hybrid"] = _absolute(values["hybrid"])
            if not values.get("lambdas"):
                values["lambdas"] = parse_lambdas(THESIS_LAMBDAS)
        elif values.get("lambdas"):
            raise InvadersError("--lambdas sweeps a hybrid: give --hybrid POLICY_RUN DISC_RUN too")
        if values.get("discriminator"):
            values["discriminator"] = _absolute([values["discriminator"]])[0]
        for key in ("players", "sources", "holdout_players", "reference_players"):
            values[key] = list(values[key]) if values.get(key) else None
        if values["players"] and values["holdout_players"]:
            raise InvadersError(
                "--holdout-players chooses the players scored; give it or --player, not both"
            )
        reference = set(values["reference_players"] or ())
        scored = set(values["holdout_players"] or values["players"] or ())
        if reference & scored:
            raise InvadersError(
                f"--reference-players and the scored players both name "
                f"{', '.join(sorted(reference & scored))}; a player is on one side"
            )
        if values.get("per_player"):
            values["per_player"] = _absolute(values["per_player"])
            if values.get("hybrid") or values.get("compare") or values.get("judgements"):
                raise InvadersError(
                    "--per-player compares imitators with their players: give --agent rows "
                    "(the pooled imitators) beside it, not --hybrid, --compare or --judgements"
                )
        else:
            values["per_player"] = None
        values["matched"] = parse_matched(values["matched"]) if values.get("matched") else None
        if values["matched"] and values["per_player"]:
            raise InvadersError("--matched compares the evaluation's rows: not with --per-player")
        if values.get("identifier"):
            if not values["per_player"]:
                raise InvadersError("--identifier is the attribution test of --per-player")
            values["identifier"] = _absolute([values["identifier"]])[0]
        plan = cls(**values)
        if plan.per_player:
            return plan
        if not plan.candidate_rows:
            raise InvadersError("give at least one --agent RUN, --compare RECORDINGS or --hybrid")
        return plan

    def args(self) -> dict:
        """The manifest's ``args`` (without ``matched`` where it is not asked for, so that the
        manifests of evaluations begun before it existed resume)."""
        args = dataclasses.asdict(self)
        if args["matched"] is None:
            del args["matched"]
        return args

    @property
    def scored_players(self) -> list[str] | None:
        """The players whose recordings the rows are compared with (None: all)."""
        return self.holdout_players or self.players

    @property
    def reference_rows(self) -> bool:
        """Whether the table has the human-reference (and human-null) rows."""
        return bool(self.holdout_players or self.reference_players)

    @property
    def candidate_rows(self) -> int:
        return len(self.agents) + len(self.compare) + len(self.lambdas)


def resumed_plan(saved: Any, given: dict[str, Any], where: Path) -> EvaluationPlan:
    """The plan an evaluation in progress was started with (its manifest's ``saved`` args,
    checked as a file's values), refusing a given flag whose value differs from it."""
    plan = EvaluationPlan.from_saved(saved, where)
    if not given:
        return plan
    asked = EvaluationPlan.make(**{**plan.args(), **given})
    fields = {f.name: f for f in dataclasses.fields(EvaluationPlan)}
    changed = [flag_name(fields[k]) for k in given if getattr(asked, k) != getattr(plan, k)]
    if changed:
        raise InvadersError(
            f"--resume continues the evaluation with its own arguments ({where}); drop "
            + ", ".join(changed)
        )
    return plan
