"""A2C training throughput: this project's A2C against Stable-Baselines3's, on the same machine.

    python benchmarks/bench_a2c.py [--steps 30000] [--envs 8 16] [--repeats 1] [--subproc]
    python benchmarks/bench_a2c.py --quick   # smoke test: 1,000 timed steps, 8 envs only

Needs the ``bench`` extra (``pip install -e ".[bench]"``, i.e. stable-baselines3).

Measures agent (env) steps per second, summed over envs, of whole training: rollout collection
plus the update, as each library's training loop runs them. Variants, each with the same number
of envs ``N`` and the same Nature CNN actor-critic (3 conv + fc 512, linear policy and value
heads on a shared trunk):

* ours: ``models.a2c.train`` with ``A2CConfig(num_envs=N, num_steps=20)`` (Adam), stepping
  ale_py's native ``AtariVectorEnv`` (``collector.env.make_vector_env``).
* SB3: ``A2C("CnnPolicy", n_steps=20, ent_coef=0.01, vf_coef=0.5)`` with SB3's default optimizer
  (RMSprop, alpha 0.99, eps 1e-5), on a ``DummyVecEnv`` of N envs built by ``make_vec_env``: each
  is ``ALE/SpaceInvaders-v5`` with ``frameskip=1``, sticky actions off and the 6-action set,
  wrapped in ``Monitor`` + ``AtariWrapper(noop_max=0, frame_skip=4, 84x84,
  terminal_on_life_loss=False, clip_reward=False)``, then ``VecFrameStack(4)`` +
  ``VecTransposeImage``: the same game and the same observation shape as ours.
* SB3 rl-zoo (reference): the rl-baselines3-zoo Atari A2C settings (``n_steps=5``,
  ``vf_coef=0.25``, ``ent_coef=0.01``, ``RMSpropTFLike(eps=1e-5)``) on the same env stack, at
  16 envs (the zoo's ``n_envs``; the largest ``--envs`` if 16 is not among them).
* SB3 SubprocVecEnv (only with ``--subproc``): the SB3 variant with one process per env.

Timing: every variant runs in one training call of ``warm-up + --steps`` steps (both rounded up
to whole updates of ``N x n_steps``). Each loop's own per-update hook gives a timestamp after
every update (ours: ``RunDir.log``; SB3: a callback at each rollout start and at training end).
The rate is the steps done between the first timestamp at or after the warm-up and the last one,
divided by the time between them. So model and env construction, the warm-up and our final
checkpoint are all outside the timed window. Variants are interleaved per env count (ours, then
SB3, alternating which goes first in each repeat) so both see the same machine state; with
``--repeats`` > 1 the median is reported. ``torch.set_num_threads(2)`` and
``OMP_WAIT_POLICY=PASSIVE`` apply to every variant.
"""

from __future__ import annotations

import os

# Before torch is imported (by models, SB3 or anything else): spinning OpenMP threads collapse
# throughput on a shared 2-core machine (see models/__init__.py). Applies to both libraries.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import contextlib
import dataclasses
import io
import statistics
import tempfile
import time
from collections.abc import Callable

import ale_py
import gymnasium as gym
import torch

from collector.env import EnvConfig
from models.a2c import A2CConfig, train
from models.common import RunDir

try:
    import stable_baselines3
    from stable_baselines3 import A2C
    from stable_baselines3.common.atari_wrappers import AtariWrapper
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.sb2_compat.rmsprop_tf_like import RMSpropTFLike
    from stable_baselines3.common.vec_env import (
        DummyVecEnv,
        SubprocVecEnv,
        VecFrameStack,
        VecTransposeImage,
    )
except ImportError:  # pragma: no cover - a message instead of a traceback
    raise SystemExit('bench_a2c needs stable-baselines3: pip install -e ".[bench]"') from None

NUM_THREADS = 2
NUM_STEPS = 20  # per env per update, ours and SB3's main variant
ZOO_ENVS = 16

Marks = list[tuple[float, int]]  # (perf_counter after an update, steps done so far)


def rate_from_marks(marks: Marks, warmup: int) -> tuple[float, int, float]:
    """Steps/s between the first mark at or after ``warmup`` steps and the last mark."""
    timed = [m for m in marks if m[1] >= warmup]
    if len(timed) < 2:
        raise RuntimeError(f"too few updates after the warm-up to time ({len(timed)})")
    (t0, s0), (t1, s1) = timed[0], timed[-1]
    return (s1 - s0) / (t1 - t0), s1 - s0, t1 - t0


def round_up(x: int, batch: int) -> int:
    return -(-x // batch) * batch


def warmup_steps(warmup: int, batch: int) -> int:
    """At least one update, so the window never starts at SB3's mark before its first rollout."""
    return max(round_up(warmup, batch), batch)


# -- ours ----------------------------------------------------------------------------------------
class TimedRunDir(RunDir):
    """A ``RunDir`` that notes the time of every logged update (one ``log`` call per update)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.marks: Marks = []

    def log(self, row: dict) -> None:
        self.marks.append((time.perf_counter(), int(row["steps"])))
        super().log(row)


def run_ours(
    num_envs: int, warmup: int, steps: int, seed: int, **settings
) -> tuple[float, int, float]:
    """``settings``: other ``A2CConfig`` fields (``precision="bf16"``)."""
    batch = num_envs * NUM_STEPS
    warm = warmup_steps(warmup, batch)
    cfg = A2CConfig(
        steps=warm + round_up(steps, batch),
        num_envs=num_envs,
        num_steps=NUM_STEPS,
        seed=seed,
        save_every=10**9,  # no checkpoint inside the timed window
        **settings,
    )
    torch.set_num_threads(NUM_THREADS)
    with tempfile.TemporaryDirectory(prefix="bench_a2c_") as tmp:
        run = TimedRunDir(tmp, resume=False)
        with contextlib.redirect_stderr(io.StringIO()):  # the progress bar
            train(cfg, run, torch.device("cpu"))
        return rate_from_marks(run.marks, warm)


# -- Stable-Baselines3 ---------------------------------------------------------------------------
def make_sb3_base_env() -> gym.Env:
    """The same game as ours: ``collector.env.make_env`` itself (frameskip 1, no sticky
    actions, 6 actions, 108,000-frame limit)."""
    from collector.env import make_env  # importing it registers ALE in SubprocVecEnv workers

    return make_env(EnvConfig())


# AtariWrapper in SB3 2.x adds FireResetEnv whenever the game has a FIRE action (Space Invaders
# does), with no argument to turn it off: every reset also takes FIRE and then RIGHT for one
# agent step each (8 frames, not counted as steps). Ours has no fire reset. Its warning about
# "NoFrameskip-v4" envs is met by v5 with frameskip=1 and sticky actions off (the same emulator
# stepping). Everything else that differs from ours is turned off here.
ATARI_WRAPPER_KWARGS = dict(
    noop_max=0,
    frame_skip=4,
    screen_size=84,
    terminal_on_life_loss=False,
    clip_reward=False,
)


class Sb3Timer(BaseCallback):
    """Notes the time after every update: at each rollout start (the previous update is done)
    and at the end of training."""

    def __init__(self):
        super().__init__()
        self.marks: Marks = []

    def _mark(self) -> None:
        self.marks.append((time.perf_counter(), int(self.model.num_timesteps)))

    def _on_rollout_start(self) -> None:
        self._mark()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self._mark()


def run_sb3(
    num_envs: int, warmup: int, steps: int, seed: int, *, zoo: bool = False, subproc: bool = False
) -> tuple[float, int, float]:
    n_steps = 5 if zoo else NUM_STEPS
    batch = num_envs * n_steps
    warm = warmup_steps(warmup, batch)
    torch.set_num_threads(NUM_THREADS)
    venv = make_vec_env(
        make_sb3_base_env,
        n_envs=num_envs,
        seed=seed,
        wrapper_class=AtariWrapper,
        wrapper_kwargs=ATARI_WRAPPER_KWARGS,
        vec_env_cls=SubprocVecEnv if subproc else DummyVecEnv,
    )
    venv = VecTransposeImage(VecFrameStack(venv, n_stack=4))
    if zoo:
        kwargs = dict(
            n_steps=5,
            ent_coef=0.01,
            vf_coef=0.25,
            policy_kwargs=dict(optimizer_class=RMSpropTFLike, optimizer_kwargs=dict(eps=1e-5)),
        )
    else:
        kwargs = dict(n_steps=NUM_STEPS, ent_coef=0.01, vf_coef=0.5)
    model = A2C("CnnPolicy", venv, seed=seed, device="cpu", verbose=0, **kwargs)
    # a logger with no outputs: SB3's default makes a folder in the temporary directory per run
    model.set_logger(Logger(folder=None, output_formats=[]))
    timer = Sb3Timer()
    try:
        model.learn(total_timesteps=warm + round_up(steps, batch), callback=timer)
    finally:
        venv.close()
    return rate_from_marks(timer.marks, warm)


# -- the benchmark -------------------------------------------------------------------------------
@dataclasses.dataclass
class Variant:
    name: str
    envs: int
    fn: Callable[[], tuple[float, int, float]]
    rates: list[float] = dataclasses.field(default_factory=list)
    timed: list[tuple[int, float]] = dataclasses.field(default_factory=list)

    @property
    def rate(self) -> float:
        return statistics.median(self.rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30_000, help="timed env steps per variant")
    ap.add_argument("--warmup", type=int, default=2_000, help="untimed env steps first")
    ap.add_argument("--envs", type=int, nargs="+", default=[8, 16], help="env counts N")
    ap.add_argument("--repeats", type=int, default=1, help="rounds; the median is reported")
    ap.add_argument("--subproc", action="store_true", help="add SB3 with SubprocVecEnv")
    ap.add_argument("--no-zoo", action="store_true", help="leave out the rl-zoo reference row")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: 1,000 timed steps after 500 warm-up, 8 envs only",
    )
    args = ap.parse_args()
    if args.quick:
        args.steps, args.warmup, args.envs = 1_000, 500, [8]
    torch.set_num_threads(NUM_THREADS)

    def bind(fn, *a, **kw):
        return lambda: fn(*a, **kw)

    w, s, seed = args.warmup, args.steps, args.seed
    zoo_envs = ZOO_ENVS if ZOO_ENVS in args.envs else max(args.envs)
    groups: list[list[Variant]] = []
    for n in args.envs:
        group = [
            Variant("ours (A2CConfig, num_steps=20)", n, bind(run_ours, n, w, s, seed)),
            Variant("SB3 A2C, n_steps=20, DummyVecEnv", n, bind(run_sb3, n, w, s, seed)),
        ]
        if args.subproc:
            group.append(
                Variant(
                    "SB3 A2C, n_steps=20, SubprocVecEnv",
                    n,
                    bind(run_sb3, n, w, s, seed, subproc=True),
                )
            )
        if not args.no_zoo and n == zoo_envs:
            group.append(
                Variant(
                    "SB3 A2C, rl-zoo Atari (n_steps=5), DummyVecEnv",
                    n,
                    bind(run_sb3, n, w, s, seed, zoo=True),
                )
            )
        groups.append(group)

    for r in range(args.repeats):
        for group in groups:
            for v in group if r % 2 == 0 else group[::-1]:
                rate, done, secs = v.fn()
                v.rates.append(rate)
                v.timed.append((done, secs))
                print(
                    f"round {r + 1}: {v.name}, {v.envs} envs: {rate:,.0f} steps/s "
                    f"({done:,} steps in {secs:.1f} s)",
                    flush=True,
                )

    print(
        f"\nstable-baselines3 {stable_baselines3.__version__}, torch {torch.__version__}, "
        f"ale-py {ale_py.__version__}, gymnasium {gym.__version__}; "
        f"torch threads {torch.get_num_threads()}, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, {os.cpu_count()} CPUs"
    )
    print(
        f"{args.steps:,} timed steps per variant after {args.warmup:,} warm-up steps "
        f"(rounded up to whole updates); {args.repeats} round(s), median shown\n"
    )
    print("| variant | envs | steps/s | ratio vs SB3 (same envs) |")
    print("|---|---|---|---|")
    for group in groups:
        ours, sb3 = group[0], group[1]
        for v in group:
            if v is ours:
                ratio = f"**{ours.rate / sb3.rate:.2f}**"
            elif v is sb3:
                ratio = "1.00 (baseline)"
            else:
                ratio = f"{v.rate / sb3.rate:.2f} (ours / this: {ours.rate / v.rate:.2f})"
            print(f"| {v.name} | {v.envs} | {v.rate:,.0f} | {ratio} |")
    if args.repeats > 1:
        print()
        for group in groups:
            ours, sb3 = group[0], group[1]
            per_round = ", ".join(
                f"{a / b:.2f}" for a, b in zip(ours.rates, sb3.rates, strict=True)
            )
            print(f"ours / SB3 per round, {ours.envs} envs: {per_round}")


if __name__ == "__main__":
    main()
