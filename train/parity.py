"""Parity of an exported model with the trained one, measured through the car's loader.

Every export compares the file it staged, loaded by ``load_policy`` exactly as
the car loads it, with the trained model on ``count`` states: half observed in
simulator rollouts with random actions (the readings a car meets), half
uniform in ``[RANGE_MIN_M, RANGE_MAX_M]`` (the corners rollouts rarely visit).
The ONNX check compares Q-values with torch; the table check compares greedy
actions of the float table, the npz and the compiled C lookup. Actions are
compared with the run's safety shield (``deploy/shield.py``) applied on every
side: the trained policy's, the loaded model's (from the file's metadata) and
the C lookup's (the header's own table, ``cheader``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from echodrive.deploy.discretize import state_index
from echodrive.deploy.policy import Policy, TablePolicy
from echodrive.deploy.shield import allowed_actions, shielded_greedy
from echodrive.errors import ConfigError
from echodrive.firmware_bridge.fields import metres_to_mm
from echodrive.layout import NUM_SENSORS, RANGE_MAX_M, RANGE_MIN_M
from echodrive.train import cheader

MAX_ABS_DQ = 1e-5  # max |Q_onnx - Q_torch|, here per unit of max |Q| (see onnx_parity)
PARITY_STATES = 100_000  # states per parity check by default (the export's minimum)
SINGLE_SAMPLE_STATES = 2_000  # states also run one by one through Policy.act()
_CHUNK = 16_384  # states per batched forward pass
ROLLOUT_ENVS = 200  # parallel rollouts for the simulator half of the states
MM_SWEEP_MAX = 4001  # [mm] every m in 0..MM_SWEEP_MAX on all sensors crosses every bin edge


@dataclass(frozen=True)
class ParityStates:
    """States [m] float32 ``(n, 7)`` from simulator rollouts and uniform in range."""

    rollout: np.ndarray
    uniform: np.ndarray

    @property
    def all(self) -> np.ndarray:
        return np.concatenate([self.rollout, self.uniform])


def parity_states(scenario: str, count: int, seed: int) -> ParityStates:
    """``count`` states: ``count // 2`` observed in rollouts of ``scenario``, the rest uniform.

    One generator, seeded by ``seed``, draws the rollouts' random actions and
    then the uniform states, so the states depend on ``seed`` alone.
    """
    from echodrive.sim.baselines import random_policy
    from echodrive.sim.rollout import Rollout

    if count < 2:
        raise ConfigError(f"parity needs at least 2 states, got {count}")
    rng = np.random.default_rng(seed)
    n_roll = count // 2
    with Rollout(lambda obs: random_policy(obs, rng), ROLLOUT_ENVS, scenario, seed=seed) as roll:
        chunks, have = [roll.obs], len(roll.obs)
        while have < n_roll:
            chunks.append(roll.step().obs)
            have += len(chunks[-1])
    rollout = np.concatenate(chunks)[:n_roll].astype(np.float32)
    uniform = rng.uniform(RANGE_MIN_M, RANGE_MAX_M, (count - n_roll, NUM_SENSORS))
    return ParityStates(rollout, uniform.astype(np.float32))


def _torch_q(net: Any, states: np.ndarray, *, double: bool = False) -> np.ndarray:
    """Q-values of ``net`` in float32 as trained, or in float64 as the exact reference."""
    import copy

    import torch

    model = copy.deepcopy(net).double() if double else net
    with torch.no_grad():
        parts = [
            model(
                torch.from_numpy(states[i : i + _CHUNK]).to(next(model.parameters()).dtype)
            ).numpy()
            for i in range(0, len(states), _CHUNK)
        ]
    return np.concatenate(parts)


def _single_sample(policy: Policy, states: np.ndarray, batch_actions: np.ndarray):
    """Run the first states one by one through ``act()`` and ``q_values()``, the car's path.

    Returns how often ``act()`` disagrees with ``act_batch`` and the per-reading Q-values.
    """
    n = min(SINGLE_SAMPLE_STATES, len(states))
    mismatches = sum(int(policy.act(states[i])) != int(batch_actions[i]) for i in range(n))
    return mismatches, np.stack([policy.q_values(states[i]) for i in range(n)])


def _shield_report(policy: Policy, shield: np.ndarray | None) -> dict[str, Any]:
    """The trained and the loaded safety shield (4 x 7 [m]); they must be equal."""
    trained = np.zeros_like(policy.shield) if shield is None else np.asarray(shield, np.float32)
    return {
        "shield_m": trained.tolist(),
        "loaded_shield_m": policy.shield.tolist(),
        "shield_matches": bool(np.array_equal(policy.shield, trained)),
    }


def _shielded(q: np.ndarray, ranges: np.ndarray, shield: np.ndarray | None) -> np.ndarray:
    """The trained policy's actions: the best of what ``shield`` allows on ``ranges``."""
    if shield is None:
        return q.argmax(axis=1)
    return shielded_greedy(q, allowed_actions(ranges, shield))


def onnx_parity(
    policy: Policy, net: Any, states: ParityStates, *, shield: np.ndarray | None
) -> dict[str, Any]:
    """Compare the loaded ONNX policy with the torch network on every parity state.

    The limit is ``MAX_ABS_DQ`` per unit of the largest ``|Q|`` (at least 1):
    float32 rounding alone puts Q-values of size ~100 some 1e-5 apart (the
    spacing of float32 at 64..128 is 7.6e-6), so a bare 1e-5 would fail any
    correct export of a net with the trainer's output scale. Both runtimes'
    distances from the float64 result are reported to show that noise floor.
    A greedy flip needs torch's two best Q-values within ``2 * max|dQ|``;
    such near-tie flips are counted, never hidden, and any other flip fails.
    The actions, safety shield applied (``shield`` trained, the file's own
    loaded), are held to the same rule.
    """
    s = states.all
    q_t = _torch_q(net, s).astype(np.float32)
    q_o = np.concatenate(
        [policy.q_values_batch(s[i : i + _CHUNK]) for i in range(0, len(s), _CHUNK)]
    )
    q_exact = _torch_q(net, s, double=True)
    dq = np.abs(q_o - q_t).max(axis=1)
    q_abs_max = float(np.abs(q_t).max())
    limit = MAX_ABS_DQ * max(1.0, q_abs_max)
    top2 = np.sort(q_t, axis=1)[:, -2:]
    near_tie = (top2[:, 1] - top2[:, 0]) <= 2 * limit
    flip = q_t.argmax(axis=1) != q_o.argmax(axis=1)
    trained_actions = _shielded(q_t, s, shield)
    loaded_actions = np.concatenate(
        [policy.act_batch(s[i : i + _CHUNK]) for i in range(0, len(s), _CHUNK)]
    )
    action_flip = trained_actions != loaded_actions
    n_roll = len(states.rollout)
    report: dict[str, Any] = {"states": len(s)}
    for name, part in (("rollout", slice(0, n_roll)), ("uniform", slice(n_roll, None))):
        report[name] = {
            "states": len(dq[part]),
            "max_abs_dq": float(dq[part].max()),
            "greedy_mismatches": int(flip[part].sum()),
        }
    single, q_single = _single_sample(policy, s, loaded_actions)
    single_dq = float(np.abs(q_single - q_t[: len(q_single)]).max())
    report.update(
        max_abs_dq=float(dq.max()),
        max_abs_dq_limit=limit,
        states_over_abs_dq_1e5=int((dq > MAX_ABS_DQ).sum()),
        q_abs_max=q_abs_max,
        torch_max_abs_error_vs_float64=float(np.abs(q_t - q_exact).max()),
        onnx_max_abs_error_vs_float64=float(np.abs(q_o - q_exact).max()),
        greedy_mismatches=int(flip.sum()),
        greedy_mismatches_not_near_tie=int((flip & ~near_tie).sum()),
        torch_near_ties=int(near_tie.sum()),
        action_mismatches=int(action_flip.sum()),
        action_mismatches_not_near_tie=int((action_flip & ~near_tie).sum()),
        **_shield_report(policy, shield),
        single_sample_states=min(SINGLE_SAMPLE_STATES, len(s)),
        single_sample_mismatches=single,
        single_sample_max_abs_dq=single_dq,
    )
    report["passed"] = (
        max(report["max_abs_dq"], single_dq) <= limit
        and report["greedy_mismatches_not_near_tie"] == 0
        and report["action_mismatches_not_near_tie"] == 0
        and report["shield_matches"]
        and single == 0
    )
    return report


def table_parity(
    q_table: np.ndarray,
    bin_edges_m: np.ndarray,
    policy: TablePolicy,
    states: ParityStates,
    c_exe: Path | None,
    c_skip_reason: str | None = None,
    *,
    shield: np.ndarray | None,
) -> dict[str, Any]:
    """Greedy actions of the float table vs the loaded npz vs the compiled C lookup.

    The C lookup takes whole millimetres, so it is compared on the states
    rounded to millimetres (plus every ``m`` in 0..MM_SWEEP_MAX mm on all seven
    sensors at once, which crosses every bin edge), against the float table
    at ``float32(m / 1000)`` metres. The npz's and the C lookup's actions are
    compared with the float table's under the safety shield (``shield``
    trained, each file's own loaded); the dequantised Q-values with the raw table.
    """
    s = states.all
    q_s = q_table[state_index(s, bin_edges_m)]
    float_greedy = q_s.argmax(axis=1)
    trained_actions = _shielded(q_s, s, shield)
    npz_actions = policy.act_batch(s)
    dequant = policy.q_values_batch(s).argmax(axis=1)
    rows_deq = policy.q_fixed.argmax(axis=1) != q_table.argmax(axis=1)
    report: dict[str, Any] = {
        "states": len(s),
        "npz_mismatches": int((npz_actions != trained_actions).sum()),
        "single_sample_states": min(SINGLE_SAMPLE_STATES, len(s)),
        "single_sample_mismatches": _single_sample(policy, s, npz_actions)[0],
        "dequantized_argmax_differs_states": int((dequant != float_greedy).sum()),
        "dequantized_argmax_differs_rows": int(rows_deq.sum()),
        "table_rows": len(q_table),
        "rows_all_tied": int((q_table == q_table[:, :1]).all(axis=1).sum()),
        "tie_rule": "lowest action id (np.argmax order: FORWARD, STOP, LEFT, RIGHT)",
        **_shield_report(policy, shield),
    }
    sweep = np.repeat(np.arange(0, MM_SWEEP_MAX + 1)[:, None], NUM_SENSORS, axis=1)
    mm = np.concatenate([metres_to_mm(s), sweep])
    at_mm = cheader.mm_to_metres(mm)
    want = _shielded(q_table[state_index(at_mm, bin_edges_m)], at_mm, shield)
    report["npz_mm_states"] = len(mm)
    report["npz_mm_mismatches"] = int((policy.act_batch(at_mm) != want).sum())
    if c_exe is None:
        report.update(c_states=0, c_mismatches=None, c_skipped=c_skip_reason or "no C lookup")
    else:
        c_actions = cheader.run_lookup(c_exe, mm)
        report.update(c_states=len(mm), c_mismatches=int((c_actions != want).sum()), c_skipped=None)
    report["passed"] = (
        report["npz_mismatches"] == 0
        and report["shield_matches"]
        and report["single_sample_mismatches"] == 0
        and report["npz_mm_mismatches"] == 0
        and report["c_mismatches"] in (0, None)
    )
    return report
