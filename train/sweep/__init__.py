"""Sweeps over seeds and hyperparameters on Ray Tune: ``echodrive sweep``.

Each trial is an ordinary run folder trained by the same loop as ``echodrive
train`` and scored by the same evaluation as ``echodrive evaluate``; Ray Tune
schedules the trials on one machine or a cluster. Ray is imported only when a
sweep runs, so plain training and the car never load it.

- ``spec.py``: the typed spec from flags, a TOML file or ``sweep.json``;
- ``space.py``: sweepable hyperparameter names, typed values, the Tune space;
- ``trial.py``: one trial's run folder (train, resume, evaluate) and the
  function Tune calls;
- ``tuner.py``: Ray's start, the one ``Tuner``, the progress line;
- ``results.py``: ``results.csv`` / ``results.json``, the table, plots;
- ``cli.py``: ``echodrive sweep``; ``bench.py``: ``echodrive bench sweep``.
"""
