"""What `aid train dppo` and `aid train ppo` share: the checks of the flags both have, and
running a trainer with its stops and errors turned into exit codes and one-line reasons."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Optional

import typer

from launcher.commands.options import bad, check_connect, port_option, seeds_option, warn_seed_range


def plotted_only(out: Path, plot_only: bool) -> bool:
    """--plot-only: redraw OUT/curves.png from the log and say so (True: nothing else to do)."""
    if not plot_only:
        return False
    from trainer.dppo.log import plot_curves

    if not (out / "train_log.csv").exists():
        raise bad("--out", f"{out} has no train_log.csv")
    typer.echo(f"wrote {plot_curves(out)}")
    return True


def common_options(scale: str, scales: dict, eval_seeds: str, connect: Optional[str],
                   port: str) -> tuple[list[int], int]:
    """--scale, --eval-seeds, --connect and --port checked: (validation seeds, port)."""
    if scale not in scales:
        raise bad("--scale", f"unknown scale {scale!r} (choose from {', '.join(scales)})")
    seeds = [] if eval_seeds.strip() == "none" else seeds_option(eval_seeds, "--eval-seeds")
    warn_seed_range(seeds, range(100, 200), "validation")
    if connect is not None:
        check_connect(connect)
    return seeds, port_option(port)


def run_trainer(name: str, train: Callable[[], dict], out: Path,
                connect: Optional[str]) -> None:
    """Run a trainer; Ctrl-C keeps its state (exit 130), its errors name the flag (exit 2);
    print where the best checkpoint went."""
    from belief_service.transport.bus import BusError
    from trainer.dppo.config import TrainError

    try:
        summary = train()
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: workers are stopped, the state is kept
        typer.echo(f"{name}: stopped; `--resume` continues the run in {out}", err=True)
        raise typer.Exit(130) from None
    except TrainError as e:
        raise bad(e.param, str(e)) from None
    except BusError as e:
        raise bad("--connect" if connect else "--port", str(e)) from None
    best = summary["best_eval_trace"]
    where = (f"best validation trace {best:.2f} -> {out}/best" if best != float("inf")
             else f"not evaluated -> {out}/last")
    episodes = f", {summary['episodes']} episodes" if "episodes" in summary else ""
    typer.echo(f"{name}: {summary['iterations']} iterations{episodes} in "
               f"{summary['wall_time_s']:.0f} s; {where}; curves {summary['curves']}")
