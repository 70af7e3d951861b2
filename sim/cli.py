"""``echodrive sim``: watch a policy or drive with the arrow keys in a window, or write a screenshot."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from echodrive.sim.scenario import DEFAULT_SCENARIO

POLICY_CHOICES = ("rule", "random", "forward", "stop")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sim",
        help="watch a policy drive (or drive with the arrow keys) in a window, or write a PNG",
        description="Without --screenshot: a window in which --policy or --model drives, "
        "or you do with the arrow keys (UP or no key forward, DOWN stop, LEFT/RIGHT turn; "
        "a held arrow overrides a policy). h shows the keys, space pauses, n steps once while "
        "paused, r starts a new episode, q or Esc quits. A crash shows CRASH for 1.5 s, then a "
        "new episode starts with the next seed. With --screenshot: headless, runs --steps "
        "steps of the policy (default rule) and writes a PNG.",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    p.add_argument(
        "--scenario",
        help=f"scenario name (default: the model's, else {DEFAULT_SCENARIO})",
    )
    p.add_argument("--screenshot", type=Path, metavar="PNG", help="write a PNG and exit (headless)")
    p.add_argument("--steps", type=int, default=60, help="steps before the screenshot (default 60)")
    p.add_argument(
        "--policy",
        choices=POLICY_CHOICES,
        help="a baseline drives: " + ", ".join(POLICY_CHOICES) + " (--screenshot default: rule)",
    )
    p.add_argument(
        "--model",
        metavar="PATH",
        help="a trained policy drives: an exported policy.onnx or qtable.npz, or a run folder",
    )
    p.add_argument(
        "--recovery",
        choices=("on", "off"),
        default="on",
        help="with --policy or --model: the recovery manoeuvres drive above it when it is "
        "stuck, as on the car, shown in the status line (default on)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from echodrive.errors import ConfigError
    from echodrive.paths import output_file

    if args.steps < 0:
        raise ConfigError(f"--steps must be >= 0, got {args.steps}")
    if args.screenshot is not None:
        output_file(args.screenshot, "--screenshot")
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        if args.policy is None and args.model is None:
            args.policy = "rule"
        return _screenshot(args, _policy(args))
    return _interactive(args)


def _policy(args: argparse.Namespace):
    """The ``GreedyPolicy`` of --policy or --model, or None when the arrow keys drive."""
    if args.policy is None and args.model is None:
        return None
    from echodrive.train.evaluate import policy_from_baseline, resolve_policy

    if args.model is None:
        return policy_from_baseline(args.policy, args.seed)
    return resolve_policy(args.model, args.policy)


def _scenario(args: argparse.Namespace, policy) -> str:
    """--scenario, else the one the model was trained in; warns if that has changed since."""
    from echodrive.sim import get_scenario, scenario_hash

    name = args.scenario or (policy.scenario if policy else None) or DEFAULT_SCENARIO
    cfg = get_scenario(name)
    if policy is not None and policy.scenario_hash not in (None, scenario_hash(cfg)):
        print(
            f"echodrive: warning: {policy.source} was trained on a different version of "
            f"scenario {name!r}",
            file=sys.stderr,
        )
    return name


def _screenshot(args: argparse.Namespace, policy) -> int:
    from echodrive.atomic import atomic_output
    from echodrive.sim import UrbanEnv

    recovery = args.recovery == "on" and policy.recovery is not None
    driver = policy.driver(recovery)
    env = UrbanEnv(_scenario(args, policy), render_mode="rgb_array", manoeuvres=recovery)
    obs, info = env.reset(seed=args.seed)
    for _ in range(args.steps):
        obs, _r, term, trunc, info = env.step(int(driver(obs[None])[0]))
        if term or trunc:
            break
    env.render()
    out = args.screenshot
    with atomic_output(out) as fh:
        env._renderer.save_png(fh)
    env.close()
    crash = f", crashed into {info['collision'].kind}" if info["collision"] else ""
    print(f"wrote {out} after {info['step']} steps, {info['distance_m']:.1f} m{crash}")
    return 0


def _interactive(args: argparse.Namespace) -> int:
    from echodrive.errors import EchodriveError
    from echodrive.sim import UrbanEnv
    from echodrive.sim.render import Window, display_problem

    problem = display_problem()
    if problem is not None:
        raise EchodriveError(f"{problem}; write a picture instead: {_screenshot_hint(args)}")
    policy = _policy(args)
    recovery = policy is not None and args.recovery == "on" and policy.recovery is not None
    env = UrbanEnv(_scenario(args, policy), manoeuvres=recovery)
    driver = "you" if policy is None else args.model or policy.name
    drive = policy.driver(recovery) if policy else None
    window = Window(env, seed=args.seed, policy=drive, driver=driver)
    print(f"echodrive sim: {driver} driving; h in the window lists the keys, q quits")
    window.run()
    return 0


def _screenshot_hint(args: argparse.Namespace) -> str:
    """The ``--screenshot`` command that shows what this window would have shown."""
    words = ["echodrive sim"]
    words.append(f"--model {args.model}" if args.model else f"--policy {args.policy or 'rule'}")
    if args.scenario:
        words.append(f"--scenario {args.scenario}")
    if args.seed:
        words.append(f"--seed {args.seed}")
    words.append("--steps 100 --screenshot FILE.png")
    return " ".join(words)
