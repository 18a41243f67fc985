"""Takeover and objects runs under Ray (issue 37, docs/cluster.md): ``rollout --from-human
--cluster`` writes the same continuations as the local run, its parts are checked on arrival
and a run cut short resumes without playing its finished parts again; an objects run's rollout
on Ray plays the episodes it plays here.

The default suite plays the tasks in this process
(:func:`analysis.cluster_takeover.takeover_task` is a plain function), so parts, their checks,
the resume plan and the merge are tested without Ray; the tests on a local Ray node
(test_cluster's fixture: 30 s and more to start on 2 shared cores) are slow-marked."""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import analysis.cluster_takeover as cluster_takeover
from analysis.cluster import CONTINUATIONS_PER_TASK, RayRollouts, RolloutJob, ray_available
from analysis.cluster_takeover import (
    TakeoverJob,
    merge_takeover,
    part_name,
    plan_takeover,
    takeover_task,
    task_plan,
    write_part,
)
from analysis.rollout import RolloutOptions, rollout, safe_name
from analysis.takeover import BATCH, takeover
from collector.errors import InvadersError
from collector.recording import Recording
from collector.replay import file_sha256, replay_episode
from collector.takeover import sample_starts
from invaders.cli import main
from models.checkpoint import save_networks
from models.networks import ActorCritic, ObjectsActorCritic
from models.policy import AgentSpec, CheckpointRef, build

from . import test_cluster
from .conftest import SHORT

ray_local = test_cluster.ray_local  # the fixture: one local Ray node for the module
needs_ray = pytest.mark.skipif(not ray_available(), reason="Ray (the cluster extra) is missing")
#: What keeps apart two plays of the same continuations: the wall clock, and the digest over it.
CLOCK = ("started", "metadata_sha256")
STARTS, STEPS = 3, 8


@pytest.fixture(scope="module")
def people(recording_path, tmp_path_factory):
    """A folder holding a copy of the session's shield_shoot recording (two episodes)."""
    folder = tmp_path_factory.mktemp("takeover-cluster") / "people"
    folder.mkdir()
    shutil.copy(recording_path, folder / "shield_shoot.h5")
    return folder


@pytest.fixture(scope="module")
def objects_run(tmp_path_factory):
    """An untrained objects policy (seeded weights), trained in the SHORT game."""
    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("objects-run") / "objects.pt"
    save_networks(path, "a2c", {"policy": ObjectsActorCritic()}, SHORT)
    return path


def _played(path):
    with Recording(path) as rec:
        return rec.metadata, [
            (
                ep.actions.copy(),
                ep.rewards.copy(),
                ep.lives.copy(),
                ep.ram.copy(),
                ep.frame_number.copy(),
                ep.frames[:] if ep.has_frames else None,
                ep.attrs,
            )
            for ep in rec
        ]


def _same_continuations(a, b) -> None:
    meta_a, eps_a = _played(a)
    meta_b, eps_b = _played(b)
    assert len(eps_a) == len(eps_b) == STARTS
    for key in (
        "continuation_steps",
        "rollout_seed",
        "source",
        "player",
        "env_config",
        "has_frames",
    ):
        assert meta_a[key] == meta_b[key]
    for (*cols_a, attrs_a), (*cols_b, attrs_b) in zip(eps_a, eps_b, strict=True):
        for x, y in zip(cols_a, cols_b, strict=True):
            assert (x is None and y is None) or np.array_equal(x, y)
        assert {k: v for k, v in attrs_a.items() if k not in CLOCK} == {
            k: v for k, v in attrs_b.items() if k not in CLOCK
        }  # the seed, the start, the score, the length, the end
        assert set(attrs_a) == set(attrs_b)


def _blobs(path: Path) -> tuple:
    data = path.read_bytes()
    return path.name, data, file_sha256(path)


def test_parts_played_apart_are_checked_resumed_and_merged_into_the_local_file(
    people, objects_run, tmp_path
):
    """Each task's part is checked before it is kept (a part of other continuations is refused,
    nothing is written); a run cut short plans only what no part holds; the merged file has the
    local run's continuations (frames too), its starts named from its own folder, and
    replays."""
    spec = AgentSpec(CheckpointRef.of(objects_run))
    policy = build(spec)
    local = takeover(policy, people, tmp_path / "here", starts=STARTS, steps=STEPS, seed=5,
                     store_frames=True, progress=False)  # fmt: skip
    source = people / "shield_shoot.h5"
    moments = sample_starts([source], STARTS, steps=STEPS, seed=5)
    path = tmp_path / "there" / local.name
    job = TakeoverJob(spec, tuple(moments), path, SHORT, safe_name(policy.name), 5, STEPS,
                      store_frames=True)  # fmt: skip
    assert plan_takeover(job, 2) == ([], [(0, 2), (2, 1)], [])
    # the default task size batches a network's continuations as one machine does
    assert CONTINUATIONS_PER_TASK % BATCH == 0
    assert plan_takeover(job, None)[1] == [(0, STARTS)]
    threads = torch.get_num_threads()  # a task sets its worker's threads
    try:
        answers = {}
        for chunk in ((0, 2), (2, 1)):
            blobs = _blobs(objects_run), _blobs(source)
            answers[chunk] = takeover_task(task_plan(job, *chunk), "cpu", 1, 1, *blobs)
    finally:
        torch.set_num_threads(threads)
    # a worker's part of continuations 0-1 sent back as 1-2 is refused, and nothing is kept
    wrong = [(part_name(1, 2), answers[0, 2][0][1])]
    with pytest.raises(InvadersError, match=r"part-00001-00002.h5 does not hold continuations 1-2"):
        write_part(job, 1, 2, wrong)
    assert list(job.parts.iterdir()) == []
    with pytest.raises(InvadersError, match="unexpected file"):
        write_part(job, 0, 2, [(part_name(0, 3), answers[0, 2][0][1])])
    write_part(job, 0, 2, answers[0, 2])
    # cut short here: the same job, whatever its task size, plays only the third continuation
    assert plan_takeover(job, 2)[:2] == plan_takeover(job, 1)[:2] == ([(0, 2)], [(2, 1)])
    shutil.copy(job.parts / part_name(0, 2), job.parts / part_name(1, 2))
    with pytest.raises(InvadersError, match="holds other continuations than this takeover's"):
        plan_takeover(job, 2)
    (job.parts / part_name(1, 2)).rename(job.parts / "notes.txt")
    with pytest.raises(InvadersError, match=r"holds notes\.txt, which is not a part of a takeover"):
        plan_takeover(job, 2)
    (job.parts / "notes.txt").unlink()
    write_part(job, 2, 1, answers[2, 1])
    kept, chunks, _ = plan_takeover(job, 2)
    assert (kept, chunks) == ([(0, 2), (2, 1)], [])
    assert merge_takeover(job, kept) == path
    _same_continuations(local, path)
    assert not job.parts.exists()  # the parts are gone once merged
    with Recording(path) as rec:
        assert rec.episodes[0].start.file == os.path.relpath(source, path.parent)
        assert replay_episode(rec.episodes[0]).ok


@pytest.mark.slow  # a local Ray node: 30 s and more to start here
@needs_ray
def test_takeover_on_ray_is_the_local_one_and_resumes_without_its_finished_parts(
    people,
    objects_run,
    tmp_path,
    ray_local,
    monkeypatch,
):
    spec = AgentSpec(CheckpointRef.of(objects_run))
    policy = build(spec)
    assert policy.observation == "objects"
    local = takeover(policy, people, tmp_path / "here", starts=STARTS, steps=STEPS, seed=5,
                     progress=False)  # fmt: skip
    args = ["rollout", "--agent", str(objects_run), "--from-human", str(people)]
    args += ["--starts", str(STARTS), "--steps", str(STEPS), "--seed", "5", "--device", "cpu"]
    out = tmp_path / "ray"
    # the command on the running Ray (``auto``), two continuations a task: two tasks
    assert main([*args, "--out", str(out), "--cluster", "auto", "--episodes-per-task", "2"]) == 0
    there = out / local.name
    _same_continuations(local, there)
    assert not cluster_takeover.parts_folder(there).exists()  # the parts are gone once merged

    # a run cut short after its parts came back, and one of them lost: the same command plays
    # only the lost one
    again = tmp_path / "again"
    moments = sample_starts([people / "shield_shoot.h5"], STARTS, steps=STEPS, seed=5)
    job = TakeoverJob(spec, tuple(moments), again / local.name, SHORT, safe_name(policy.name),
                      5, STEPS)  # fmt: skip

    def cut(*_args):
        raise KeyboardInterrupt

    takeovers = cluster_takeover.RayTakeovers(ray_local[0], per_task=1)
    with monkeypatch.context() as m:
        m.setattr(cluster_takeover, "merge_takeover", cut)
        with pytest.raises(KeyboardInterrupt):
            takeovers.result(takeovers.submit(job))
    parts = sorted(p.name for p in job.parts.iterdir())
    assert parts == [part_name(c, 1) for c in range(STARTS)]
    (job.parts / part_name(1, 1)).unlink()
    planned = []

    def spy(job, per_task):
        plan = plan_takeover(job, per_task)
        planned.append(plan[1])
        return plan

    monkeypatch.setattr(cluster_takeover, "plan_takeover", spy)
    assert main([*args, "--out", str(again), "--cluster", "auto"]) == 0
    assert planned[-1] == [(1, 1)]  # only the lost part was played again
    _same_continuations(local, again / local.name)
    assert not job.parts.exists()


@pytest.mark.slow  # a local Ray node: 30 s and more to start here
@needs_ray
def test_pixels_and_scripted_players_continue_on_ray_as_here(people, tmp_path, ray_local):
    """A pixels network (its frame stack from the person's last steps) and a scripted player
    (which watches the person's game up to each start) continue as they do here."""
    torch.manual_seed(4)
    pixels = tmp_path / "pixels.pt"
    save_networks(pixels, "a2c", {"policy": ActorCritic()}, SHORT)
    for who in (["--agent", str(pixels)], ["--scripted", "shield_shoot", "--epsilon", "0.3"]):
        args = ["rollout", *who, "--from-human", str(people), "--starts", str(STARTS)]
        args += ["--steps", str(STEPS), "--seed", "2", "--device", "cpu", "--name", "p"]
        assert main([*args, "--out", str(tmp_path / "here")]) == 0
        assert main([*args, "--out", str(tmp_path / "ray"), "--cluster", "auto"]) == 0
        _same_continuations(tmp_path / "here" / "p-takeover.h5", tmp_path / "ray" / "p-takeover.h5")
        for f in (tmp_path / "here" / "p-takeover.h5", tmp_path / "ray" / "p-takeover.h5"):
            f.unlink()


@pytest.mark.slow  # a local Ray node: 30 s and more to start here
@needs_ray
def test_an_objects_runs_rollout_on_ray_plays_the_same_episodes(objects_run, tmp_path, ray_local):
    spec = AgentSpec(CheckpointRef.of(objects_run))
    options = dict(episodes=2, num_envs=2, seed=4, config=SHORT, name="obj")
    here = rollout(build(spec), tmp_path / "here", progress=False, **options)
    executor = RayRollouts(ray_local[0])
    job = RolloutJob(spec, tmp_path / "ray", RolloutOptions(**options))
    there = executor.result(executor.submit(job))
    assert [p.name for p in there] == [p.name for p in here]
    for a, b in zip(here, there, strict=True):
        with Recording(a) as ra, Recording(b) as rb:
            assert len(ra) == len(rb) >= 1
            for ea, eb in zip(ra, rb, strict=True):
                assert ea.seed == eb.seed
                assert np.array_equal(ea.actions, eb.actions)
                assert np.array_equal(ea.ram, eb.ram)


def test_episodes_per_task_without_cluster_is_one_sentence(people, tmp_path, capsys):
    args = ["rollout", "--scripted", "random", "--from-human", str(people), "--out", str(tmp_path)]
    assert main([*args, "--starts", "3", "--steps", "8", "--episodes-per-task", "2"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "invaders: error: --episodes-per-task splits the continuations into Ray tasks: give "
        "--cluster"
    ]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@needs_ray
def test_nothing_of_the_cluster_is_left(ray_local):
    """Runs last in this module: test_cluster's check on this module's Ray node."""
    test_cluster.test_nothing_of_the_cluster_is_left(ray_local)
