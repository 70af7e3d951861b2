"""The sweep's one Ray Tune ``Tuner``: Ray's start, the trials, the progress line.

Tune generates the trials (a grid over the seeds and ``--grid`` values,
``--num-samples`` draws of the ``--sample`` distributions, seeded by
``sample_seed`` and held constant across the grid so every seed and grid
value of one draw shares its hyperparameters), schedules them one CPU each,
retries crashed ones (``--retries``) and keeps its own records in
``DIR/tune``. Each trial is named by its index and values (``0003_lr=0.001_seed=1``)
and writes its run folder to ``DIR/trials/<name>``.

``--resume`` runs the same Tuner again: the seeded generator makes the same
trials with the same names, so each one finds its run folder and reports a
finished run as it is or continues an unfinished one from its checkpoint.
``Tuner.restore`` is not used: it unpickles Ray's saved experiment state,
and run folders hold everything a trial needs.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import re
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from echodrive.train.sweep.space import format_value, tune_param_space
from echodrive.train.sweep.spec import RaySettings, SweepSpec
from echodrive.train.sweep.trial import TrialPlan, echodrive_trial

TUNE_DIR = "tune"  # Ray Tune's own records, inside the sweep folder
MAX_NAME_CHARS = 120  # trial (and run folder) names are cut here; the index keeps them unique


@dataclass(frozen=True)
class TrialOutcome:
    """One trial as the sweep's results see it."""

    name: str
    seed: int
    values: dict[str, Any]  # the swept hyperparameters
    metrics: dict[str, Any]  # what the trial reported (empty if it failed)
    error: str | None  # one line: the exception's type and message

    @property
    def status(self) -> str:
        """``ok``, ``failed``, or ``unfinished`` (stopped before it reported, e.g. by Ctrl-C)."""
        if self.error is not None:
            return "failed"
        return "ok" if self.metrics else "unfinished"


@contextlib.contextmanager
def ray_session(settings: RaySettings) -> Iterator[float]:
    """Ray for a sweep: a local one (dashboard off) or the cluster at ``settings.address``.

    Yields Ray's start-up time [s]; Ray is shut down on the way out (a local
    Ray stops; a cluster keeps running).
    """
    import ray

    from echodrive.errors import EchodriveError

    if settings.address is not None:
        _check_reachable(settings.address)
    kwargs: dict[str, Any] = {
        "include_dashboard": False,
        "log_to_driver": False,  # trials' output stays in Ray's session logs
        "logging_level": logging.WARNING,
    }
    address = settings.address
    if address is None:
        # "local" always starts a new Ray: None would join whatever RAY_ADDRESS or
        # the last `ray start` on this machine names (even a cluster that is gone).
        address = "local"
        kwargs["num_cpus"] = settings.num_cpus or os.cpu_count() or 1
    started = time.monotonic()
    try:
        ray.init(address=address, **kwargs)
    except ConnectionError as exc:
        raise EchodriveError(f"--address {settings.address}: {exc}") from None
    except Exception as exc:  # Ray raises a bare Exception when its node does not come up
        if settings.address is not None:
            raise
        raise EchodriveError(
            f"the local Ray did not start ({' '.join(str(exc).split())}); "
            "a very busy machine can delay it past Ray's timeout: try again"
        ) from None
    try:
        yield time.monotonic() - started
    finally:
        ray.shutdown()


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """ConfigError unless something listens at ``HOST:PORT`` (Ray would retry for minutes)."""
    from echodrive.errors import ConfigError

    host, sep, port = address.rpartition(":")
    if address == "auto" or "://" in address or not sep or not port.isdigit():
        return  # "auto" and ray:// addresses are Ray's to resolve
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(
            f"--address {address}: no Ray cluster answers there ({exc.strerror or exc}); "
            "start one with `ray start --head` or check the address"
        ) from None


def trial_name(trial: Any, swept: tuple[str, ...]) -> str:
    """``INDEX_name=value_..._seed=S`` from Tune's trial id and config, safe as a folder name."""
    index = int(trial.trial_id.rsplit("_", 1)[-1])
    parts = [f"{index:04d}"]
    parts += [f"{name}={format_value(trial.config[name])}" for name in swept]
    parts.append(f"seed={trial.config['seed']}")
    return re.sub(r"[^A-Za-z0-9._=+-]", "-", "_".join(parts))[:MAX_NAME_CHARS]


def _error_line(error: BaseException) -> str:
    """``Type: message`` of the exception a trial raised (Ray wraps it)."""
    cause = getattr(error, "cause", None) or error
    text = " ".join(str(cause).split()) or "(no message)"
    return f"{type(cause).__name__}: {text}"[:500]


def _last_error_line(trial: Any) -> str:
    """The last line of the traceback Tune wrote for ``trial``: the exception and message."""
    try:
        lines = Path(trial.error_file).read_text(encoding="utf-8").strip().splitlines()
    except (OSError, TypeError, UnicodeDecodeError):
        return "see the table at the end"
    return lines[-1].strip() if lines else "see the table at the end"


def _progress(total: int, stream: TextIO) -> Any:
    """A Tune callback printing ``sweep: D/T done, R running, F failed`` on every change."""
    from ray import tune

    class Progress(tune.Callback):
        def __init__(self) -> None:
            self.running: set[str] = set()
            self.done: set[str] = set()
            self.failed: set[str] = set()

        def _show(self) -> None:
            print(
                f"sweep: {len(self.done)}/{total} done, {len(self.running)} running, "
                f"{len(self.failed)} failed",
                file=stream,
                flush=True,
            )

        def on_trial_start(self, iteration, trials, trial, **info) -> None:
            self.running.add(trial.trial_id)
            self._show()

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            self.running.discard(trial.trial_id)
            self.done.add(trial.trial_id)
            self._show()

        def on_trial_error(self, iteration, trials, trial, **info) -> None:
            self.running.discard(trial.trial_id)
            self.failed.add(trial.trial_id)
            print(f"sweep: trial {trial} failed: {_last_error_line(trial)}", file=stream)
            self._show()

    return Progress()


@contextlib.contextmanager
def _quiet_tune() -> Iterator[None]:
    """Tune logs each failure's traceback and a closing summary; the sweep reports its own."""
    logger = logging.getLogger("ray.tune")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def run_trials(
    spec: SweepSpec, settings: RaySettings, stream: TextIO = sys.stderr
) -> list[TrialOutcome]:
    """Run every trial of ``spec`` through one Tuner (Ray must be up); outcomes by name."""
    # Tune's newer console output prints its own banner whatever ``verbose`` says;
    # the classic one is silent at verbose=0, and the sweep prints its own progress.
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    from ray import tune
    from ray.tune.search.basic_variant import BasicVariantGenerator

    trainable = tune.with_resources(
        tune.with_parameters(echodrive_trial, plan=TrialPlan.of(spec)), {"cpu": 1}
    )
    names = functools.partial(trial_name, swept=spec.swept)
    tuner = tune.Tuner(
        trainable,
        param_space=tune_param_space(spec.seeds, dict(spec.grid), dict(spec.sample)),
        tune_config=tune.TuneConfig(
            num_samples=spec.num_samples,
            # Tune ignores TuneConfig.max_concurrent_trials beside a generator of our own.
            search_alg=BasicVariantGenerator(
                max_concurrent=settings.max_concurrent or 0,
                constant_grid_search=True,
                random_state=spec.sample_seed,
            ),
            # A trial's process carries nothing over but loaded modules; reusing it
            # spares each trial Ray's worker start and the simulator's imports.
            reuse_actors=True,
            trial_name_creator=names,
            trial_dirname_creator=names,
        ),
        run_config=tune.RunConfig(
            name=TUNE_DIR,
            storage_path=str(spec.out),
            verbose=0,
            failure_config=tune.FailureConfig(max_failures=settings.retries),
            callbacks=[_progress(spec.num_trials, stream)],
        ),
    )
    with _quiet_tune():
        grid = tuner.fit()
    outcomes = []
    for result in grid:
        config = dict(result.config or {})
        error = result.error
        outcomes.append(
            TrialOutcome(
                name=Path(result.path).name,
                seed=int(config.get("seed", -1)),
                values={n: config.get(n) for n in spec.swept},
                metrics={} if error is not None else dict(result.metrics or {}),
                error=None if error is None else _error_line(error),
            )
        )
    return sorted(outcomes, key=lambda o: o.name)
