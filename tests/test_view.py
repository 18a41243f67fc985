"""`invaders view --save`: the .rrd holds both streams, frame for frame, and a blueprint."""

from collections import Counter

import torch
from rerun.chunk import RrdReader

from collector.recording import Recording
from models.common import save_checkpoint
from models.networks import ActorCritic

from .conftest import run_cli

SAMPLE = "recordings/sample/scripted_shield_shoot_eps0.05.h5"


def test_view_saves_human_and_agent_side_by_side(tmp_path):
    torch.manual_seed(0)
    agent = tmp_path / "a2c.pt"
    save_checkpoint(
        agent, "a2c", {"model": ActorCritic().state_dict(), "obs_shape": [4, 84, 84], "step": 0}
    )
    out = tmp_path / "view.rrd"
    r = run_cli("view", SAMPLE, "--episode", "1", "--agent", str(agent), "--save", str(out))
    assert r.returncode == 0, r.stderr
    rows: Counter = Counter()
    reader = RrdReader(out)
    for chunk in reader.stream():
        rows[chunk.entity_path] += chunk.num_rows
    with Recording(SAMPLE) as rec:
        human_steps = rec.episode(1).agent_steps
    assert rows["/human/frame"] == human_steps
    assert rows["/agent/frame"] > 0  # the agent's own game from the same seed
    assert rows["/plots/policy/human_loglik"] == human_steps
    assert rows["/agent/probabilities"] == rows["/agent/frame"] + 1  # + the static placeholder
    assert any(e.kind == "blueprint" for e in reader.blueprints())
    again = run_cli("view", SAMPLE, "--agent", str(agent), "--save", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr
