"""`aid train ppo`: the command's flags, checked, turned into a PPOTrainConfig."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from launcher.commands.options import bad, make_scenario, planner_list
from launcher.commands.train_common import common_options, plotted_only, run_trainer


def train_ppo_cmd(
    out: Path = typer.Option(..., help="run directory (last/, best/, train_log.csv, "
                             "curves.png, train_state.pt)"),
    init: Optional[Path] = typer.Option(None, help="intentmaipp checkpoint to continue from "
                                        "[default: a fresh network of --scale's size]"),
    workers: int = typer.Option(2, min=0, help="rollout worker processes spawned here "
                                "(0: only workers started by hand with --connect)"),
    resume: bool = typer.Option(False, help="continue the run in OUT after a stop or crash"),
    connect: Optional[str] = typer.Option(None, help="join this router (tcp/HOST:PORT) "
                                          "instead of starting one"),
    port: str = typer.Option("7447", help="router port on 127.0.0.1; 0 or auto: a free one"),
    run_name: Optional[str] = typer.Option(None, "--run", help="run name in the keys "
                                           "aid/train/<run>/ [default: OUT's name]"),
    scale: str = typer.Option("cpu", help="preset: cpu (embedding 32, 2 layers x 2 heads, "
                              "FF 128; 8 episodes, 4 epochs, minibatch 256, lr 1e-4, grad "
                              "norm 1, shaped reward) or reference (128, 3 x 8, 512; 50, 8, "
                              "512, 5e-5, none, terminal)"),
    iterations: Optional[int] = typer.Option(None, min=1, help="total iterations "
                                             "(default: --scale's)"),
    episodes_per_iter: Optional[int] = typer.Option(None, min=1, help="team episodes an "
                                                    "iteration (default: --scale's)"),
    epochs: Optional[int] = typer.Option(None, min=1, help="PPO epochs (default: --scale's)"),
    minibatch: Optional[int] = typer.Option(None, min=1, help="decisions a minibatch "
                                            "(default: --scale's)"),
    lr: Optional[float] = typer.Option(None, help="learning rate, x0.96 every 32 updates "
                                       "(default: --scale's)"),
    clip: float = typer.Option(0.2, help="PPO clip"),
    reward: Optional[str] = typer.Option(None, help="terminal or shaped (default: --scale's)"),
    action: str = typer.Option("sampled", help="sampled (on-policy: the walked hop is drawn "
                               "from the pointer) or best (the best of 8 sampled paths by "
                               "predicted trace, the whole path the action)"),
    max_grad_norm: Optional[float] = typer.Option(None, help="gradient norm clip "
                                                  "(default: --scale's)"),
    target_kl: Optional[float] = typer.Option(None, help="skip the rest of an iteration's "
                                              "minibatches once one's approx-KL exceeds this"),
    agents: int = typer.Option(3, min=1, help="team size"),
    eval_every: int = typer.Option(10, min=0, help="iterations between evaluations"),
    eval_seeds: str = typer.Option("100-129", help="validation seeds (100-199); 'none': skip"),
    max_minutes: Optional[float] = typer.Option(None, help="stop after this many minutes"),
    threads: int = typer.Option(2, min=1, help="torch threads of the trainer"),
    plot_only: bool = typer.Option(False, help="only redraw OUT/curves.png from the log"),
    scenario_overrides: dict = None,
):
    """PPO training of the IntentMAIPP pointer policy: a trainer and rollout workers on zenoh."""
    from trainer.ppo.core import PPOConfig
    from trainer.ppo.run import SCALES, PPOTrainConfig, train_ppo

    if plotted_only(out, plot_only):
        return
    seed_list, port_n = common_options(scale, SCALES, eval_seeds, connect, port)
    preset = SCALES[scale]
    if init is not None:
        planner_list(f"intentmaipp:{init}", "--init")  # loadable, or say why not
    try:
        ppo = PPOConfig(lr=preset["lr"] if lr is None else lr, clip=clip,
                        epochs=epochs or preset["epochs"],
                        minibatch=minibatch or preset["minibatch"],
                        reward=reward or preset["reward"], target_kl=target_kl,
                        action=action,
                        max_grad_norm=preset["max_grad_norm"] if max_grad_norm is None
                        else max_grad_norm)
    except ValueError as e:
        names = (("action", "--action"), ("reward", "--reward"), ("clip", "--clip"),
                 ("target_kl", "--target-kl"), ("lr", "--lr"))
        raise bad(next((f for k, f in names if k in str(e)), "--lr"), str(e)) from None
    cfg = PPOTrainConfig(init=init, out=out, scenario=make_scenario(scenario_overrides, agents),
                         ppo=ppo, pointer=preset["pointer"], scale=scale,
                         iterations=iterations or preset["iterations"],
                         episodes_per_iter=episodes_per_iter or preset["episodes_per_iter"],
                         workers=workers, run=run_name, port=port_n, connect=connect,
                         eval_every=eval_every, eval_seeds=seed_list, max_minutes=max_minutes,
                         resume=resume, threads=threads)
    run_trainer("ppo", lambda: train_ppo(cfg, typer.echo), out, connect)
