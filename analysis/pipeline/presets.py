"""The experiment pipeline's presets: the thesis's own numbers (Table 5.1, Table A.1), the budgets
of each ``--scale`` (:class:`Scale`, :data:`SCALES`), and every result-setting against the
thesis's with the reason for each deviation (:func:`settings_rows`, :func:`settings_table`:
the report's and ``--print-plan``'s deviation table)."""

from __future__ import annotations

from dataclasses import dataclass

# The thesis's numbers, copied from its text (5.5.1 Table 5.1 and appendix A, Table A.1). Scores
# there are the shaped return of B.1 (+1 per alien, -5 per life), lengths agent steps.
THESIS_TABLE_5_1 = {  # name: (mean episode score, mean episode length)
    "Human": (4.67, 902.03),
    "A2C-GAIL": (-11.90, 426.30),
    "A2C": (33.20, 1093.80),
}
# name: (policy likelihood, reward Z-score, episode score, length Z-score, disc. reward, pair KL)
THESIS_TABLE_A_1 = {
    "a2c_model": (-4.77972, 2.8165, 33.2, 1.11483, 0.00231342, 2.73048),
    "hybrid_lam_0.000": (-1.74375, 1.17135, -7.2, 1.40722, 5.08242, 2.15605),
    "hybrid_lam_0.080": (-1.74738, 1.40496, 7.3, 1.50127, 4.49132, 2.40947),
    "hybrid_lam_0.160": (-1.74654, 0.983802, 0.3, 1.37512, 5.25002, 2.42748),
    "hybrid_lam_0.240": (-1.74808, 0.96406, 1.7, 1.00492, 5.77154, 2.46312),
    "hybrid_lam_0.320": (-1.75107, 1.30296, 3.6, 1.5151, 5.52948, 2.43462),
    "hybrid_lam_0.400": (-1.75161, 1.24374, 7.4, 1.1255, 3.30222, 2.55552),
    "hybrid_lam_0.480": (-1.75379, 1.67477, 5.1, 1.63675, 5.30675, 2.58446),
    "hybrid_lam_0.560": (-1.75422, 1.10883, -3.5, 1.62437, 6.79383, 2.5816),
    "hybrid_lam_0.640": (-1.75532, 1.24045, 0.9, 1.25135, 5.35763, 2.48657),
    "hybrid_lam_0.720": (-1.75595, 1.30625, 0.5, 1.40203, 5.74207, 2.56655),
    "hybrid_lam_0.800": (-1.75678, 1.52341, 7.7, 1.35337, 4.93273, 2.55758),
    "hybrid_lam_0.880": (-1.75645, 1.39838, 9.3, 1.06414, 3.90177, 2.56226),
    "hybrid_lam_0.960": (-1.75798, 1.80967, -0.4, 1.96943, 6.72612, 2.62607),
    "hybrid_lam_1.040": (-1.76117, 1.49709, 11.1, 1.11653, 4.04588, 2.63288),
    "hybrid_lam_1.120": (-1.76129, 1.67148, 5.4, 1.62123, 5.56308, 2.64164),
    "hybrid_lam_1.200": (-1.76267, 1.53986, 9, 1.25444, 4.99194, 2.56275),
    "hybrid_lam_1.280": (-1.76331, 1.37864, 9.7, 0.96417, 3.95315, 2.56961),
    "hybrid_lam_1.360": (-1.76665, 1.38851, 11, 1.09552, 3.66257, 2.59049),
    "hybrid_lam_1.440": (-1.7672, 1.08909, 5.9, 1.03313, 4.98112, 2.6813),
    "hybrid_lam_1.520": (-1.76558, 1.07593, -2.9, 1.28827, 6.13521, 2.72655),
    "hybrid_lam_1.600": (-1.76628, 1.41154, 13.5, 0.983147, 3.72604, 2.66811),
    "hybrid_lam_1.680": (-1.76908, 1.03645, -2.3, 1.42926, 6.15837, 2.65395),
    "hybrid_lam_1.760": (-1.77003, 1.70438, 4, 1.75981, 6.18236, 2.67785),
    "hybrid_lam_1.840": (-1.77242, 1.14503, -0.8, 1.3286, 5.41162, 2.70298),
    "hybrid_lam_1.920": (-1.77244, 1.1549, -1.7, 1.22862, 6.2183, 2.76307),
    "hybrid_lam_2.000": (-1.77269, 1.80309, 6.2, 1.7157, 4.88072, 2.59342),
}


@dataclass(frozen=True)
class Scale:
    """One preset's settings. Those with a thesis value in :data:`THESIS_SETTINGS` are compared
    with it in the report's deviation table; the rest (``disc_chunk``, ``disc_val_every``,
    ``disc_save_every``, ``envs``, ``cohort_frames``) are bookkeeping that changes no result,
    or (``bc_updates``, ``bc_lambdas``) set rows the thesis does not have (issue 20)."""

    a2c_steps: int
    gail_steps: int
    trpo_steps: int
    betas: tuple[float, ...]
    disc_max: int
    disc_patience: int  # chunks without a better held-out accuracy before stopping; 0: off
    disc_chunk: int  # iterations between held-out checks of the early stopping
    disc_val_every: int
    disc_save_every: int
    lambdas: str
    episodes: int
    envs: int  # envs each evaluated row plays at once
    max_frames: int | None  # truncate the cohort's (and so every rollout's) episodes
    cohort_frames: bool
    # Issue 20's rows, not from the thesis: BC's updates (2.3.1 gives no budget; 5,000 is
    # `train bc`'s default) and the lambdas of the BC-hybrid and of the held-out hybrids.
    bc_updates: int = 5_000
    bc_lambdas: str = "0,0.5,1,2"
    # The batch shapes of B.2 / B.3 / B.4, the same at every scale.
    a2c_envs: int = 4
    a2c_num_steps: int = 20
    gail_envs: int = 4
    gail_num_steps: int = 20
    g_steps: int = 3
    d_steps: int = 1
    trpo_envs: int = 1
    trpo_num_steps: int = 20
    disc_batch: int = 240


SCALES = {
    "full": Scale(
        # The thesis gives no A2C budget; its A2C scored a shaped 33.2, and the mid run's 2M
        # steps reached 6.6 (benchmarks/RESULTS.md), so the full preset trains five times longer.
        a2c_steps=10_000_000,
        gail_steps=2_500_000,  # 5.5.2: "around 2.5 x 10^6 timesteps each"
        trpo_steps=1_000_000,  # not stated for the human data
        betas=(0.01, 0.05, 0.1, 0.5, 1.0),  # 5.5.2 (its list repeats 0.01)
        disc_max=30_000,  # fig. 5.4, one run without early stopping
        disc_patience=0,
        disc_chunk=2_000,
        disc_val_every=100,
        disc_save_every=500,
        lambdas="0:2:51",
        episodes=10,
        envs=8,
        max_frames=None,
        cohort_frames=True,
    ),
    # The largest run that finishes in one working session on a 2-core CPU with --jobs 2: A2C at
    # 2M steps, the discriminator in chunks of 500 iterations with early stopping, GAIL at a
    # tenth and TRPO-GAIL at an eightieth of the thesis's 2.5M steps, and two of its five betas.
    "mid": Scale(
        a2c_steps=2_000_000,
        gail_steps=250_000,
        trpo_steps=30_000,
        betas=(0.1, 1.0),
        disc_max=4_000,
        disc_patience=2,
        disc_chunk=500,
        disc_val_every=50,
        disc_save_every=250,
        lambdas="0:2:51",
        episodes=10,
        envs=8,
        max_frames=None,
        cohort_frames=True,
    ),
    "smoke": Scale(
        a2c_steps=1_600,
        gail_steps=480,
        trpo_steps=240,
        betas=(0.1, 1.0),
        disc_max=30,
        disc_patience=1,
        disc_chunk=10,
        disc_val_every=5,
        disc_save_every=5,
        lambdas="0:2:3",
        episodes=2,
        envs=2,
        max_frames=400,
        cohort_frames=False,
        bc_updates=20,
        bc_lambdas="0,2",
    ),
}


# -- the thesis's settings, and this run's deviations from them -----------------------------------
@dataclass(frozen=True)
class ThesisSetting:
    label: str
    value: object  # None: the thesis does not state it
    where: str  # where the thesis says so (or that it does not)


#: Every :class:`Scale` field that sets a result, with the thesis's value.
THESIS_SETTINGS = {
    "a2c_envs": ThesisSetting("A2C envs", 4, "B.3"),
    "a2c_num_steps": ThesisSetting("A2C steps per env per update", 20, "B.3"),
    "a2c_steps": ThesisSetting("A2C budget (agent steps)", None, "not stated (B.3: on a GPU)"),
    "gail_envs": ThesisSetting("A2C-GAIL generator envs", 4, "B.3: B.3's A2C"),
    "gail_num_steps": ThesisSetting("A2C-GAIL steps per env per update", 20, "B.3"),
    "g_steps": ThesisSetting("GAIL generator updates per iteration", 3, "B.2, B.3"),
    "d_steps": ThesisSetting("GAIL discriminator updates per iteration", 1, "B.2, B.3"),
    "gail_steps": ThesisSetting("GAIL and mixed-reward budget (steps each)", 2_500_000, "5.5.2"),
    "trpo_envs": ThesisSetting(
        "TRPO-GAIL generator envs", 1, "B.2: a batch is 20 steps; 3 batches give 20 * 3 = 60 pairs"
    ),
    "trpo_num_steps": ThesisSetting("TRPO-GAIL steps per batch", 20, "B.2"),
    "trpo_steps": ThesisSetting("TRPO-GAIL budget (steps)", None, "not stated for the human data"),
    "betas": ThesisSetting("mixed-reward beta", (0.01, 0.05, 0.1, 0.5, 1.0), "5.5.2"),
    "disc_batch": ThesisSetting("discriminator batch (agent + data pairs)", 240, "B.4"),
    "disc_max": ThesisSetting("discriminator iterations", 30_000, "fig. 5.4"),
    "disc_patience": ThesisSetting("discriminator early stopping", 0, "fig. 5.4: none"),
    "lambdas": ThesisSetting("hybrid lambdas", "0:2:51", "5.5.4"),
    "episodes": ThesisSetting("episodes per evaluated row", None, "not stated"),
    "max_frames": ThesisSetting("episode truncation (frames)", None, "B.1: whole episodes"),
}
#: Why a preset departs from the thesis, by preset and setting (a setting without an entry
#: here falls back to :data:`DEFAULT_REASONS`).
SCALE_REASONS = {
    "mid": {
        "a2c_steps": "time: one working session (the thesis does not state its budget)",
        "gail_steps": "time: six 2.5M-step GAIL runs take most of a day on a 2-core CPU; the mid "
        "preset fits one working session",
        "trpo_steps": "time: TRPO-GAIL is the slowest trainer per step",
        "betas": "time: two of the five mixed-reward runs",
        "disc_max": "time: fits one working session; held-out accuracy had levelled off "
        "by 2,500 iterations in the 2026-12-14 mid run",
        "disc_patience": "time: stops when the held-out accuracy has not improved for this many "
        "chunks (not from the thesis)",
    },
    "smoke": {
        k: "smoke preset: tiny budgets that only prove the pipeline" for k in THESIS_SETTINGS
    },
}
DEFAULT_REASONS = {
    "a2c_steps": "our choice: the thesis's A2C scored a shaped 33.2; 2M steps scored 6.6 in the "
    "2026-12-14 mid run",
    "trpo_steps": "our choice",
    "episodes": "our choice: the thesis does not say how many rollouts each row had",
}


def _setting_text(key: str, value) -> str:
    if value is None:
        return "whole episodes" if key == "max_frames" else "not stated"
    if key == "disc_patience":
        return "off" if value == 0 else f"after {value} chunks without a better held-out accuracy"
    if isinstance(value, tuple):
        return ", ".join(f"{v:g}" for v in value)
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,}"
    return str(value)


def settings_rows(
    scale: Scale, scale_name: str, overridden: set[str], synthetic: str | bool | None
) -> list[dict[str, str]]:
    """Every result-setting of this run against the thesis: ``{label, thesis, here, status,
    why}`` with status ``same``, ``deviation`` or ``not stated``. Built from :class:`Scale`,
    :data:`THESIS_SETTINGS` and the training commands' own defaults (models.configs), so the
    report's table follows the code. ``synthetic``: ``"cohort"`` (the synthetic cohort), True
    (other scripted recordings), False (people) or None (``--data`` not read, for a plan)."""
    from models.configs import A2CConfig, GAILConfig, TRPOConfig

    rows = [
        {
            "label": "data",
            "thesis": "39 episodes of 12 people (5.5.1)",
            "here": "SYNTHETIC: scripted players"
            + (" (the 12-participant cohort of `invaders cohort`)" if synthetic == "cohort" else "")
            if synthetic
            else "the recordings given with --data",
            "status": "deviation" if synthetic else "other data",
            "why": "scripted players stand in for the thesis's people (its recordings are not "
            "public): nothing here is a statement about people"
            if synthetic
            else "the thesis's recordings are not public",
        }
    ]
    for key, t in THESIS_SETTINGS.items():
        here = getattr(scale, key)
        if t.value is None and key != "max_frames":
            status = "not stated"
        else:
            status = "same" if here == t.value else "deviation"
        if key in overridden:
            why = f"set on the command line (--{key.replace('_', '-')})"
        else:
            why = SCALE_REASONS.get(scale_name, {}).get(key) or DEFAULT_REASONS.get(key, "")
        rows.append(
            {
                "label": t.label,
                "thesis": t.where
                if status == "not stated"
                else f"{_setting_text(key, t.value)} ({t.where})",
                "here": _setting_text(key, here),
                "status": status,
                "why": why if status != "same" else "",
            }
        )
    # The training commands' own defaults where the thesis gives nothing or something else:
    # plain A2C's, A2C-GAIL's generator's (GAIL's default generator) and TRPO's.
    a2c, generator, trpo = A2CConfig(), GAILConfig().generator_config(), TRPOConfig()
    for label, config, name, status, why in (
        ("A2C Adam learning rate", a2c, "learning_rate", "not stated", "our choice"),
        (
            "A2C-GAIL generator learning rate",
            generator,
            "learning_rate",
            "not stated",
            "at A2C's 7e-4 the generator's entropy collapsed within ~10 updates (models.configs)",
        ),
        (
            "A2C-GAIL generator advantage normalisation",
            generator,
            "normalize_advantages",
            "deviation",
            "B.3's A2C does not normalise; on the dense GAIL reward raw advantages collapsed "
            "the generator's entropy within a few updates (models.configs)",
        ),
        (
            "TRPO critic",
            trpo,
            "critic",
            "not stated",
            "trpo generator: a value head on the policy's trunk (shared, sb3-contrib's "
            "CnnPolicy) or a critic CNN of its own (own, trpo_mpi); not from the thesis",
        ),
        (
            "TRPO conjugate-gradient iterations",
            trpo,
            "cg_iters",
            "not stated",
            "trpo generator: conjugate-gradient iterations (not from the thesis; trpo_mpi uses 10)",
        ),
    ):
        value = getattr(config, name)
        rows.append(
            {
                "label": label,
                "thesis": "not stated" if status == "not stated" else "none (B.3's A2C)",
                "here": f"{value:g}" if isinstance(value, float) else str(value),
                "status": status,
                "why": why,
            }
        )
    return rows


def settings_table(rows: list[dict[str, str]]) -> list[str]:
    """The deviation table (deviations first, then the settings the thesis does not state) and
    one line naming the settings that are the thesis's."""
    lines = [
        "| setting | thesis | here | status | why |",
        "|---|---|---|---|---|",
    ]
    for status in ("deviation", "other data", "not stated"):
        for r in rows:
            if r["status"] == status:
                lines.append(
                    f"| {r['label']} | {r['thesis']} | {r['here']} | {status} | {r['why']} |"
                )
    same = [f"{r['label']} {r['here']}" for r in rows if r["status"] == "same"]
    lines += ["", "As the thesis: " + ("; ".join(same) if same else "nothing") + "."]
    return lines
