"""``invaders rollout``: plugged into the ``invaders`` CLI through the ``invaders.commands``
entry point."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser(
        "rollout",
        help="play a trained agent (or a hybrid) and record its episodes",
        description="Run a policy for N episodes through the project's environment and save "
        "them as recordings (source agent:<name>), one file per env: OUT/<name>-envNN.h5. "
        "Episode k uses game seed S+k.",
    )
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--agent", metavar="RUN", help="an a2c, bc or gail run (or checkpoint)")
    who.add_argument(
        "--hybrid",
        nargs=2,
        metavar=("A2C_RUN", "DISC_RUN"),
        help="the hybrid of eq. 5.1 from an A2C run and a discriminator run",
    )
    p.add_argument("--lam", type=float, default=1.0, help="the hybrid's lambda (default 1)")
    p.add_argument("--episodes", type=int, default=10, help="episodes (default 10)")
    p.add_argument("--envs", type=int, default=8, help="envs played at once (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the recordings")
    p.add_argument("--name", default=None, help="name for the source and files")
    p.add_argument("--frames", action="store_true", help="store RGB frames too")
    p.add_argument("--overwrite", action="store_true", help="replace existing files")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    p.set_defaults(func=cmd_rollout)


def cmd_rollout(args: argparse.Namespace) -> int:
    from analysis.rollout import rollout
    from collector.recording import Recording
    from models.common import resolve_device
    from models.policy import load_hybrid, load_policy

    device = resolve_device(args.device)
    if args.hybrid:
        policy = load_hybrid(args.hybrid[0], args.hybrid[1], args.lam, device)
    else:
        policy = load_policy(args.agent, device)
    paths = rollout(
        policy,
        args.out,
        episodes=args.episodes,
        num_envs=args.envs,
        seed=args.seed,
        name=args.name,
        store_frames=args.frames,
        overwrite=args.overwrite,
    )
    scores = []
    for path in paths:
        with Recording(path) as rec:
            scores += [e.score for e in rec]
    print(
        f"recorded {len(scores)} episodes of {policy.name} in {args.out}: mean score "
        f"{sum(scores) / len(scores):.1f} (files {paths[0].name} ... {paths[-1].name})"
    )
    return 0
