"""The settings layer (collector/settings.py): one declaration per setting, one check, and one
sentence per bad value whatever it came from -- a flag, a study file, a saved file, a spec built
in code -- naming where it came from."""

import json
import re
from pathlib import Path

import pytest

from collector.env_config import EnvConfig, env_config_from
from collector.errors import InvadersError
from collector.settings import differences
from collector.web.study import load_study
from invaders.cli import build_parser
from models.configs import A2CConfig, GAILConfig, TRPOConfig

ROOT = Path(__file__).resolve().parent.parent


def refusal(make) -> str:
    with pytest.raises(InvadersError) as caught:
        make()
    return str(caught.value)


def parse(*argv: str):
    return build_parser(list(argv)).parse_args(list(argv))


def test_one_bad_value_is_one_sentence_naming_its_origin(tmp_path):
    """decision_interval = 0 from a flag, a study file, a recording's saved env config, a run's
    config.json and code (a spec's env): the same sentence, each naming where it came from."""
    study = tmp_path / "study.toml"
    study.write_text("[play]\ndecision_interval = 0\n")
    saved = json.dumps({**json.loads(EnvConfig().to_json()), "decision_interval": 0})
    tail = "decision_interval must be at least 1, not 0"
    got = {
        "flag": refusal(lambda: env_config_from(parse("play", "--decision-interval", "0"))),
        "study": refusal(lambda: load_study(study)),
        "recording": refusal(lambda: EnvConfig.from_json(saved)),
        "config.json": refusal(
            lambda: EnvConfig.from_saved(json.loads(saved), "runs/x/config.json: env_config")
        ),
        "code": refusal(lambda: EnvConfig(decision_interval=0)),
    }
    assert got == {
        "flag": "--decision-interval must be at least 1, not 0",
        "study": f"study file {study}: play.{tail}",
        "recording": f"the env_config: {tail}",
        "config.json": f"runs/x/config.json: env_config: {tail}",
        "code": "--decision-interval must be at least 1, not 0",
    }


def test_a_training_setting_and_a_spec_get_the_same_sentence_from_flags_and_files():
    from models.policy import CheckpointRef, HybridSpec

    flag = refusal(
        lambda: A2CConfig.from_flags(parse("train", "a2c", "--out", "r", "--num-envs", "0"))
    )
    saved = refusal(lambda: A2CConfig.from_saved({"num_envs": 0}, "runs/x/config.json"))
    assert flag == "--num-envs must be at least 1, not 0"
    assert saved == "runs/x/config.json: num_envs must be at least 1, not 0"
    ref = CheckpointRef("run/checkpoint.pt", "0" * 64)
    spec = refusal(lambda: HybridSpec(ref, ref, -1.0))
    manifest = refusal(
        lambda: HybridSpec.from_saved({"policy": ref, "discriminator": ref, "lam": -1.0}, "m.json")
    )
    assert spec == "--lam must be at least 0, not -1"
    assert manifest == "m.json: lam must be at least 0, not -1"


def test_gails_generator_is_nested_and_round_trips_through_config_json():
    args = parse(
        "train", "gail", "--data", "d", "--out", "r", "--generator", "trpo", "--max-kl", "0.02",
        "--gamma", "0.98", "--num-envs", "2", "--critic", "own",
    )  # fmt: skip
    cfg = GAILConfig.from_flags(args)
    assert cfg.generator == TRPOConfig(gamma=0.98, max_kl=0.02, critic="own")
    assert cfg.generator_name == "trpo" and cfg.num_envs == 2
    saved = json.loads(json.dumps(cfg.to_saved()))  # as config.json holds it
    assert saved["generator"]["kind"] == "trpo" and "max_kl" not in saved
    assert GAILConfig.from_saved(saved, "config.json") == cfg
    # GAIL's own settings reach its a2c generator (shared), and its a2c defaults are its own
    a2c = GAILConfig(num_envs=3, seed=7, steps=80)
    assert (a2c.generator.num_envs, a2c.generator.seed, a2c.generator.steps) == (3, 7, 80)
    assert a2c.generator.learning_rate == 1e-4 != A2CConfig().learning_rate
    assert GAILConfig.from_saved(json.loads(json.dumps(a2c.to_saved())), "c.json") == a2c
    # a flag of the other generator is refused, not ignored
    message = refusal(
        lambda: GAILConfig.from_flags(parse("train", "gail", "--out", "r", "--max-kl", "0.02"))
    )
    assert message.startswith("--max-kl is a setting of the trpo generator")
    assert differences(cfg, cfg.replace(generator=cfg.generator.replace(max_kl=0.5))) == [
        "--max-kl"
    ]


#: config.json files written before the generator was nested (the tree at e6ca7aa)
OLD_GAIL = {
    "trpo": {
        "steps": 2000000, "generator": "trpo", "num_envs": 2, "num_steps": 20, "g_steps": 3,
        "d_steps": 1, "alpha": 1e-08, "beta": 0.0, "gamma": 0.98, "learning_rate": 0.0003,
        "ent_coef": 0.01, "vf_coef": 0.5, "max_grad_norm": 0.5, "normalize_advantages": True,
        "max_kl": 0.02, "cg_iters": 5, "cg_damping": 0.1, "fvp_subsample": 5, "value_iters": 5,
        "critic": "shared", "disc_learning_rate": 0.00025, "disc_overlap": "auto",
        "disc_precision": "fp32", "val_every": 10, "val_max_steps": 2000, "seed": 0,
        "save_every": 50,
    },
    "a2c": {
        "steps": 2000000, "generator": "a2c", "num_envs": 4, "num_steps": 20, "g_steps": 3,
        "d_steps": 1, "alpha": 1e-08, "beta": 0.0, "gamma": None, "learning_rate": 0.0003,
        "ent_coef": 0.01, "vf_coef": 0.5, "max_grad_norm": 0.5, "normalize_advantages": True,
        "max_kl": 0.01, "cg_iters": 5, "cg_damping": 0.1, "fvp_subsample": 5, "value_iters": 5,
        "critic": "shared", "disc_learning_rate": 0.00025, "disc_overlap": "auto",
        "disc_precision": "fp32", "val_every": 10, "val_max_steps": 2000, "seed": 0,
        "save_every": 50,
    },
}  # fmt: skip


def test_an_old_gail_config_json_loads_as_it_ran():
    trpo = GAILConfig.from_saved(OLD_GAIL["trpo"], "old/config.json")
    assert trpo.generator == TRPOConfig(gamma=0.98, max_kl=0.02, critic="shared")
    assert trpo.num_envs == 2
    a2c = GAILConfig.from_saved(OLD_GAIL["a2c"], "old/config.json")
    # gamma null meant "the generator's" (0.99); the trpo settings such files also held are
    # dropped, and what the generator ran with is kept
    assert a2c.generator == GAILConfig().generator.replace(learning_rate=0.0003)
    assert a2c.generator.gamma == 0.99
    # a TRPO file from before the critic option ran with its own critic
    before = {k: v for k, v in OLD_GAIL["trpo"].items() if k != "critic"}
    assert GAILConfig.from_saved(before, "old/config.json").generator.critic == "own"
    # a bad value in an old file is named by the file and its old key
    bad = {**OLD_GAIL["trpo"], "max_kl": -1}
    assert refusal(lambda: GAILConfig.from_saved(bad, "old/config.json")) == (
        "old/config.json: max_kl must be above 0, not -1"
    )


def test_a_study_table_refuses_unknown_keys_and_names_them(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text('[play]\ngames = "many"\n')
    assert refusal(lambda: load_study(study)) == (
        f"study file {study}: play.games must be a whole number or 'unlimited', not 'many'"
    )
    assert EnvConfig.from_table({"sticky": 0.25}, "t", keys={"sticky": "repeat_action_probability"})
    message = refusal(lambda: EnvConfig.from_table({"colour": 1}, "t.toml", "play."))
    assert message.startswith("t.toml: [play] has keys this version does not know: colour")


def test_every_range_sentence_comes_from_the_settings_module():
    phrase = re.compile(r"must be at (least|most)")
    found = [
        str(path.relative_to(ROOT))
        for package in ("collector", "models", "analysis", "invaders")
        for path in (ROOT / package).rglob("*.py")
        if phrase.search(path.read_text())
    ]
    assert found == ["collector/settings.py"]
