"""What a DPPO run shows and leaves: train_log.csv (one row an iteration), the progress
bar and line, and curves.png."""

from __future__ import annotations

import csv
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from trainer.dppo.config import TrainConfig

LOG_FILE = "train_log.csv"
COLUMNS = ["iteration", "version", "wall_s", "episodes", "decisions", "reward_mean",
           "agent_return", "train_trace", "eval_trace", "eval_std", "approx_kl", "clipfrac",
           "ratio_mean", "ratio_min", "ratio_max", "first_ratio_dev", "first_approx_kl",
           "explained_variance", "pg_loss", "v_loss_first_epoch", "v_loss_last_epoch",
           "logprob_gap", "stale", "duplicates", "collect_s", "update_s", "iter_s",
           "actor_updated", "minibatches", "kl_stop"]


def write_log(out: Path, history: list[dict]) -> None:
    """train_log.csv from the history, rewritten whole: idempotent."""
    with open(out / LOG_FILE, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for row in history:
            w.writerow({k: row.get(k, "") for k in COLUMNS})


class progress_bar:
    """rich progress over the iteration's episodes when stdout is a tty; silent otherwise."""

    def __init__(self, cfg: TrainConfig, iteration: int):
        self.live = sys.stdout.isatty() if cfg.live is None else cfg.live
        self.total, self.iteration = cfg.episodes_per_iter, iteration

    def __enter__(self):
        if not self.live:
            return lambda n: None
        from rich.progress import Progress

        self.prog = Progress(transient=True)
        self.prog.start()
        task = self.prog.add_task(f"iteration {self.iteration + 1}: episodes", total=self.total)
        return lambda n: self.prog.update(task, completed=n)

    def __exit__(self, *exc):
        if self.live:
            self.prog.stop()


def progress_line(row: dict, total: int) -> str:
    ev = f"  eval {row['eval_trace']:.2f}" if "eval_trace" in row else ""
    return (f"dppo it {row['iteration']}/{total}  return {row['agent_return']:.3f}  "
            f"train trace {row['train_trace']:.1f}{ev}  kl {row['approx_kl']:.2e}  "
            f"clip {row['clipfrac']:.3f}  ev {row['explained_variance']:.2f}  ratio "
            f"{row['ratio_mean']:.4f} [{row['ratio_min']:.4f}, {row['ratio_max']:.4f}]  "
            f"v_loss {row['v_loss_last_epoch']:.3f}  stale {row['stale']}  "
            f"collect {row['collect_s']:.1f}s update {row['update_s']:.1f}s "
            f"iteration {row['iter_s']:.1f}s"
            + ("" if row["actor_updated"] else "  (critic warm-up)")
            + (f"  (KL stop after {row['minibatches']} minibatches)" if row.get("kl_stop")
               else ""))


def plot_curves(out: Path) -> Path:
    """curves.png from train_log.csv: reward, traces, KL/clip fraction, EV and ratios."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(out / LOG_FILE)))

    def col(name):
        pts = [(float(r["iteration"]), float(r[name])) for r in rows if r.get(name) not in
               ("", None)]
        return ([p[0] for p in pts], [p[1] for p in pts])

    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    if col("agent_return")[0]:
        ax[0, 0].plot(*col("agent_return"), ".-")
        ax[0, 0].set_title("mean return per agent (training episodes)")
    else:  # logs written before agent_return was
        ax[0, 0].plot(*col("reward_mean"), ".-")
        ax[0, 0].set_title("mean reward at each agent's last decision")
    ax[0, 1].plot(*col("train_trace"), ".-", label="training episodes")
    ax[0, 1].plot(*col("eval_trace"), "o-", label="evaluation (validation seeds)")
    ax[0, 1].set_title("final covariance trace")
    ax[0, 1].legend()
    ax[1, 0].plot(*col("approx_kl"), ".-", label="approx. KL")
    ax[1, 0].plot(*col("clipfrac"), ".-", label="clip fraction")
    ax[1, 0].set_yscale("symlog", linthresh=1e-6)
    ax[1, 0].legend()
    ax[1, 1].plot(*col("explained_variance"), ".-", label="explained variance")
    ax[1, 1].plot(*col("ratio_min"), ".-", label="ratio min")
    ax[1, 1].plot(*col("ratio_max"), ".-", label="ratio max")
    ax[1, 1].legend()
    for a in ax.flat:
        a.set_xlabel("iteration")
    fig.tight_layout()
    path = out / "curves.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
