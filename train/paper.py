"""The paper's own numbers, for side-by-side tables and the benchmark's targets.

Table 1: TP/FP/FN/F1 of Q-learning and SARSA during training; Table 3: all
three learners at 17,500 iterations. (Table 1 is not internally cumulative:
see ``metrics.py``.) The targets of ``echodrive bench paper`` hold the
learners to the paper's F1 on the stricter F1 with progress, and to driving
its roads: collision-free progress along the lanes on held-out seeds.
"""

from __future__ import annotations

#: Table 1: algo -> iteration -> (TP, FP, FN, F1).
TABLE1: dict[str, dict[int, tuple[int, int, int, float]]] = {
    "q-learning": {
        4000: (900, 2850, 250, 0.3673),
        8000: (4942, 3345, 287, 0.7312),
        12000: (9861, 1982, 157, 0.9021),
        16000: (14215, 1653, 132, 0.9409),
        17500: (16377, 998, 125, 0.9668),
    },
    "sarsa": {
        4000: (1178, 2647, 175, 0.4550),
        8000: (5654, 3178, 268, 0.7660),
        12000: (10185, 1687, 128, 0.9181),
        16000: (14483, 1398, 119, 0.9502),
        17500: (16450, 952, 98, 0.9690),
    },
}

#: Table 3: algo -> (TP, FP, FN, F1) at 17,500 iterations; the F1 targets.
TABLE3: dict[str, tuple[int, int, int, float]] = {
    "q-learning": (16377, 998, 125, 0.9668),
    "sarsa": (16450, 952, 98, 0.9690),
    "mlp-sarsa": (17375, 358, 68, 0.9878),
}

#: Greedy MLP-SARSA's median collision-free progress over held-out seeds.
TARGET_COLLISION_FREE_KM = 10.0  # [km]
#: Greedy SARSA's and Q-learning's median collision-free progress.
TARGET_TABULAR_COLLISION_FREE_KM = 2.0  # [km]
#: Greedy MLP-SARSA's collisions per km of progress, at most.
TARGET_COLLISIONS_PER_KM = 0.1  # [1/km]
#: Greedy MLP-SARSA's median collision-free progress with a real HC-SR04's imperfections.
TARGET_SENSOR_COLLISION_FREE_KM = 5.0  # [km]
#: Every learner has at most 1/this of the collisions per km of progress of the scripted
#: baseline that drives as it does (``rule+recovery`` under the recovery, else ``rule``).
TARGET_RULE_FACTOR = 10.0
#: Km of progress per incident (collision or stall) against the scripted baseline driving
#: with the same recovery manoeuvres: MLP-SARSA makes at least this many times its figure ...
TARGET_RECOVERY_BASELINE_FACTOR = 2.0
#: ... and the tabular learners at least match it.
TARGET_TABULAR_RECOVERY_BASELINE_FACTOR = 1.0
#: The whole ``echodrive bench paper`` should finish within this.
TARGET_BENCH_WALL_S = 600.0  # [s]
