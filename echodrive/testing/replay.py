"""What a device run should have done: its episodes replayed back to back in the simulator.

The emulator runs its episodes one after the other on one link, and the
runtime's recovery keeps its state from the end of one episode into the
next (a car has no episodes). Evaluation starts every episode afresh, so
with the recovery on the two can part at an episode's first steps. This
replays the device's episodes as the device and the runtime make them: one
car, the loaded model (``deploy.policy``), one recovery carried across.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["replay_back_to_back"]


def replay_back_to_back(
    model: str | Path, scenario: str, seeds: list[int], *, recovery: bool = True
) -> list[dict]:
    """Each episode of ``seeds`` in turn: ``{"seed", "outcome", "steps"}`` as the emulator
    reports them (``firmware_bridge/device/report.py``)."""
    from echodrive.deploy.policy import load_policy
    from echodrive.deploy.recovery import Recovery
    from echodrive.sim import UrbanEnv
    from echodrive.sim.outcomes import outcome_of

    policy = load_policy(model)
    rec = Recovery(policy.recovery) if recovery and policy.recovery is not None else None
    env = UrbanEnv(scenario, manoeuvres=rec is not None)
    episodes = []
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            while True:
                action = int(policy.act(obs))
                if rec is not None:
                    action = rec.step_one(obs.tolist(), policy.allowed(obs), action)
                obs, _r, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    collision = info["collision"] if terminated else None
                    outcome = outcome_of(collision).name
                    episodes.append({"seed": seed, "outcome": outcome, "steps": info["step"]})
                    break
    finally:
        env.close()
        policy.close()
    return episodes
