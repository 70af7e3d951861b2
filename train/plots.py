"""PNG plots of training runs: the paper's Figure 2 (F1), 3B (loss) and 3C (distance per run).

The F1 plot draws the paper's per-episode F1 and the F1 with progress
(``metrics.py``) for each run; the distance plot draws each episode's
progress along the lanes beside its odometer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from echodrive.atomic import atomic_write_bytes
from echodrive.train.checkpoint import METRICS_FILE, read_config
from echodrive.train.learners import learner_spec
from echodrive.train.metrics_csv import read_metrics

SMOOTH_EPISODES = 100  # [episodes] moving average of the noisy per-episode curves


def _column(rows: list[dict[str, str]], name: str) -> np.ndarray:
    return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])


def _smooth(y: np.ndarray, n: int = SMOOTH_EPISODES) -> np.ndarray:
    """Trailing moving average ignoring NaN (episodes without a loss value)."""
    valid = ~np.isnan(y)
    csum = np.cumsum(np.where(valid, y, 0.0))
    ccount = np.cumsum(valid)
    lo = np.maximum(np.arange(len(y)) - n, -1)
    s = csum - np.where(lo >= 0, csum[lo.clip(0)], 0.0)
    c = ccount - np.where(lo >= 0, ccount[lo.clip(0)], 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan)


def _save(fig, path: Path) -> Path:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
    return path


def write_plots(out_dir: str | Path, run_dirs: list[Path]) -> list[Path]:
    """Write ``f1.png``, ``mlp_loss.png`` (if an MLP run is given) and ``distance.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = [(read_config(d)["algo"], read_metrics(d / METRICS_FILE)) for d in run_dirs]
    written = []

    fig, ax = plt.subplots(figsize=(7, 4))
    for algo, rows in runs:
        ep = _column(rows, "episode")
        (line,) = ax.plot(ep, _column(rows, "f1"), label=f"{algo} (cumulative)")
        ax.plot(
            ep,
            _column(rows, "f1_window"),
            "--",
            color=line.get_color(),
            alpha=0.6,
            label=f"{algo} (last 1,000)",
        )
        ax.plot(
            ep,
            _column(rows, "f1_progress"),
            ":",
            color=line.get_color(),
            label=f"{algo} (with progress, cumulative)",
        )
    ax.set(xlabel="iteration (episode)", ylabel="F1", ylim=(0, 1), title="F1 during training")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    written.append(_save(fig, out_dir / "f1.png"))
    plt.close(fig)

    for algo, rows in runs:
        if learner_spec(algo).tabular:  # the tables learn without a loss
            continue
        fig, ax = plt.subplots(figsize=(7, 4))
        loss = _column(rows, "loss")
        ax.plot(_column(rows, "episode"), loss, alpha=0.3, label="per episode")
        ax.plot(_column(rows, "episode"), _smooth(loss), label=f"mean of {SMOOTH_EPISODES}")
        ax.set(
            xlabel="iteration (episode)",
            ylabel="MSE TD loss",
            yscale="log",
            title="MLP-SARSA training loss",
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        written.append(_save(fig, out_dir / "mlp_loss.png"))
        plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for algo, rows in runs:
        ep = _column(rows, "episode")
        (line,) = ax.plot(ep, _smooth(_column(rows, "progress_m")), label=f"{algo} (progress)")
        ax.plot(
            ep,
            _smooth(_column(rows, "distance_m")),
            "--",
            color=line.get_color(),
            alpha=0.6,
            label=f"{algo} (odometer)",
        )
    ax.set(
        xlabel="iteration (episode)",
        ylabel=f"per run [m], mean of {SMOOTH_EPISODES}",
        title="Progress along the lanes and distance driven per run",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    written.append(_save(fig, out_dir / "distance.png"))
    plt.close(fig)
    return written
