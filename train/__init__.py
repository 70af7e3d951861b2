"""Training: tabular Q-learning and SARSA, MLP-SARSA, the paper's F1, run folders, export.

Where things live:

- ``config.py``: typed hyperparameters and presets. Tabular: learning rate
  0.1 (paper, Algorithm 1), discount 0.95 (Algorithm 1: 0.9), 3-step
  returns; bin edges (0.3, 1.0, 2.5) m, so 4 bins per sensor and 4**7 = 16,384 states (the table the
  car stores); epsilon 0.05 -> 0 linearly over the first 300 episodes.
  MLP-SARSA: 7 -> 256 ReLU -> 4, minibatch 64, replay 10,000 (Table 2), Adam
  3e-4 annealed linearly to 5% over the run, discount 0.99, 64 parallel episodes, epsilon
  0.1 -> 0 over 500 episodes; ``--preset paper`` uses Table 2's literal
  learning rate 0.9 and discount 0.1, which look swapped.
- ``learners/``: the registry (``learner_spec(algo)``: class, hyperparameters,
  checkpoint file, tabular or not, export formats) and the learner-specific
  parts in ``tabular.py`` and ``mlp_sarsa.py`` (features, greedy action, TD
  update, their checkpoint payload and greedy policy).
- ``loop.py``: the one training loop on ``UrbanVectorEnv``; one iteration is
  one finished episode.
- ``metrics.py``: the run's cumulative F1 and a trailing 1,000-episode F1 over
  the outcomes of ``sim.outcomes`` (TP step limit reached uncrashed, FP
  obstacle, FN border); ``metrics.csv``.
- ``checkpoint.py``: the run folder contract and ``load_run`` (used by the
  exporter); atomic writes, no pickles.
- ``evaluate.py``: greedy scoring on held-out seeds and the 20 km drive,
  through ``sim.rollout``.
- ``cli.py``: ``echodrive train`` / ``evaluate``; ``bench.py``: ``echodrive
  bench paper``; ``plots.py``: Figure 2/3B/3C-style PNGs; ``paper.py``: the
  paper's own table values.
"""
