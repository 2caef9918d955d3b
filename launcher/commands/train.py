"""`aid train bc`, `distill`, `improve`, `states`, `reward` and `dppo`: flags to a config,
then the trainer."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from launcher.commands.options import (
    bad,
    make_scenario,
    planner_list,
    planning_option,
    seeds_option,
    warn_seed_range,
    with_scenario_options,
)
from launcher.commands.train_common import common_options, plotted_only, run_trainer

train_app = typer.Typer(help="Train the diffusion policy: behaviour cloning, then DPPO.",
                        no_args_is_help=True)


def data_dirs(dirs: list[Path]) -> dict:
    """Every --data directory holds expert data, and together they read as one set: their
    joined collection config."""
    from trainer.expert_data import joined_config

    for d in dirs:
        if not (d / "config.json").exists():
            raise bad("--data", f"{d} holds no expert data (run `aid collect` first)")
    try:
        return joined_config([json.loads((d / "config.json").read_text()) for d in dirs], dirs)
    except ValueError as e:
        raise bad("--data", str(e)) from None


@train_app.command("bc")
def train_bc_cmd(
    data: list[Path] = typer.Option(..., help="expert data directory from `aid collect` "
                                    "(repeat the flag to train on several as one set)"),
    out: Path = typer.Option(..., help="output directory (best/, last/, train_log.csv)"),
    preset: str = typer.Option("cpu", help="model size: cpu, reference or tiny"),
    steps: int = typer.Option(20000, min=1, help="optimizer steps"),
    batch: int = typer.Option(256, min=1, help="observations per step"),
    n_noise: int = typer.Option(4, min=1, help="noise draws per observation"),
    lr: float = typer.Option(3e-4, help="peak AdamW learning rate"),
    warmup: int = typer.Option(500, min=0, help="linear warm-up steps before the cosine"),
    eval_every: int = typer.Option(1000, min=1, help="steps between evaluations"),
    eval_seeds: str = typer.Option("100-115", help="validation seeds (100-199)"),
    eval_agents: int = typer.Option(3, min=1, help="team size of the validation episodes"),
    device: str = typer.Option("cpu", help="cpu or cuda"),
    threads: int = typer.Option(2, min=1, help="torch threads"),
    resume: bool = typer.Option(False, help="continue from OUT/train_state.pt"),
    max_minutes: Optional[float] = typer.Option(None, help="stop after this many minutes"),
    planning: Optional[str] = typer.Option(
        None, help="the checkpoint's planning settings, e.g. candidates=16,virtual=mean "
        "(used by its evaluations too) [default: none, the paper's 5 and value 0]"),
    init: Optional[Path] = typer.Option(None, help="start from this checkpoint's weights "
                                        "(same preset)"),
    freeze_encoder: bool = typer.Option(False, help="keep --init's encoder, train the "
                                        "denoiser alone (each observation encoded once)"),
    interest: bool = typer.Option(False, help="the policy also sees each node's interest "
                                  "margin (6 node features); an --init of 5 starts with "
                                  "a zero weight on it"),
):
    """Behaviour cloning on expert demonstrations; keeps the best validation checkpoint."""
    import torch
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from trainer.bc import PRESETS, BCConfig, check_belief_seen, init_encoder_state, train_bc

    if preset not in PRESETS:
        raise bad("--preset", f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise bad("--device", "CUDA is not available on this machine")
    data_config = data_dirs(data)
    seed_list = seeds_option(eval_seeds, "--eval-seeds")
    warn_seed_range(seed_list, range(100, 200), "validation")
    plan_cfg = planning_option(planning, "--planning")
    try:
        check_belief_seen(data_config, plan_cfg)
    except ValueError as e:
        raise bad("--planning", str(e)) from None
    if init is not None:
        planner_list(f"diffusion:{init}", "--init")  # loadable, or say why not
    if freeze_encoder and init is None:
        raise bad("--freeze-encoder", "needs --init, the checkpoint whose encoder is kept")
    torch.set_num_threads(threads)
    cfg = BCConfig(preset=preset, steps=steps, batch=batch, n_noise=n_noise, lr=lr,
                   warmup=warmup, eval_every=eval_every, eval_seeds=seed_list,
                   eval_agents=eval_agents, device=device, max_minutes=max_minutes,
                   planning=plan_cfg, init=init, freeze_encoder=freeze_encoder,
                   interest=interest)
    if init is not None:
        from agent_node.policy.checkpoint import load_checkpoint

        try:
            init_encoder_state(load_checkpoint(init), cfg)
        except ValueError as e:
            raise bad("--init", str(e).removeprefix("--init ")) from None
    cols = [TextColumn("bc"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
            TextColumn("loss {task.fields[loss]:.4f}"), TimeRemainingColumn()]
    with Progress(*cols, disable=not sys.stdout.isatty()) as prog:
        task = prog.add_task("bc", total=steps, loss=float("nan"))

        def advance(step: int, loss: float) -> None:  # log lines where no bar is drawn
            prog.update(task, completed=step, loss=loss)
            if not sys.stdout.isatty() and (step % 50 == 0 or step == steps):
                typer.echo(f"bc: step {step}/{steps} loss {loss:.4f}", err=True)

        summary = train_bc(data, out, cfg, resume, advance)
    typer.echo(f"trained {summary['steps']} steps in {summary['wall_time_s']:.0f} s; best "
               f"validation trace {summary['best_eval_trace']:.2f} -> {out}/best")


@train_app.command("distill")
def train_distill_cmd(
    teacher: Path = typer.Option(..., help="behaviour-cloned checkpoint to distil"),
    data: list[Path] = typer.Option(..., help="expert data directory from `aid collect` "
                                    "(repeat the flag to train on several as one set)"),
    out: Path = typer.Option(..., help="output directory (best/, last/, train_log.csv)"),
    channels: str = typer.Option("16,32", help="the student U-Net's channel widths"),
    steps: int = typer.Option(2000, min=1, help="optimizer steps"),
    batch: int = typer.Option(256, min=1, help="observations per step"),
    n_noise: int = typer.Option(4, min=1, help="noise draws per observation"),
    lr: float = typer.Option(1e-3, help="peak AdamW learning rate"),
    warmup: int = typer.Option(100, min=0, help="linear warm-up steps before the cosine"),
    eval_every: int = typer.Option(500, min=1, help="steps between evaluations"),
    eval_seeds: str = typer.Option("100-119", help="validation seeds (100-199; 8 chose the "
                                   "wrong checkpoint once); 'none': keep the lowest "
                                   "validation loss instead"),
    eval_agents: int = typer.Option(3, min=1, help="team size of the validation episodes"),
    target: str = typer.Option("noise", help="noise: learn the teacher's noise prediction "
                               "(samples with the teacher's chain); chain: learn what its "
                               "DDIM chain outputs, in one call (sampler 'direct')"),
    init: Optional[Path] = typer.Option(None, help="checkpoint whose U-Net (of the student's "
                                        "channels) the student starts from"),
    device: str = typer.Option("cpu", help="cpu or cuda"),
    threads: int = typer.Option(2, min=1, help="torch threads"),
    resume: bool = typer.Option(False, help="continue from OUT/train_state.pt"),
    max_minutes: Optional[float] = typer.Option(None, help="stop after this many minutes"),
):
    """Distil a checkpoint's denoiser into a narrower U-Net (same encoder), or its whole
    sampler into a one-step student (--target chain)."""
    import torch

    from agent_node.policy.checkpoint import CheckpointError, load_checkpoint
    from agent_node.policy.config import PolicyConfig
    from trainer.bc import check_belief_seen
    from trainer.distill import TARGETS, DistillConfig, check_chain_teacher, check_init, distill

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise bad("--device", "CUDA is not available on this machine")
    data_config = data_dirs(data)
    try:
        widths = tuple(int(c) for c in channels.split(","))
    except ValueError:
        raise bad("--channels", f"expected comma-separated integers, got {channels!r}") from None
    try:
        start = load_checkpoint(teacher)
    except CheckpointError as e:
        raise bad("--teacher", str(e)) from None
    if start.ft_denoiser is not None or start.ft_encoder is not None:
        raise bad("--teacher", f"{teacher} is fine-tuned (two denoisers); distil a "
                  "behaviour-cloned checkpoint")
    try:
        PolicyConfig.from_dict(start.config.to_dict() | {"unet_channels": list(widths)})
    except ValueError as e:
        raise bad("--channels", str(e)) from None
    if target not in TARGETS:
        raise bad("--target", f"expected one of {', '.join(TARGETS)}, got {target!r}")
    try:
        if target == "chain":
            check_chain_teacher(start.planning)
    except ValueError as e:
        raise bad("--target", f"{teacher}: {e}") from None
    try:
        check_belief_seen(data_config, start.planning)
    except ValueError as e:
        raise bad("--teacher", f"{teacher}: {e}") from None
    if init is not None:
        try:
            check_init(load_checkpoint(init).config.unet_channels, widths, init)
        except CheckpointError as e:
            raise bad("--init", str(e)) from None
        except ValueError as e:
            raise bad("--init", f"{e} (--channels)") from None
    seed_list = [] if eval_seeds == "none" else seeds_option(eval_seeds, "--eval-seeds")
    if seed_list:
        warn_seed_range(seed_list, range(100, 200), "validation")
    torch.set_num_threads(threads)
    cfg = DistillConfig(channels=widths, steps=steps, batch=batch, n_noise=n_noise, lr=lr,
                        warmup=warmup, eval_every=eval_every, eval_seeds=seed_list,
                        eval_agents=eval_agents, device=device, max_minutes=max_minutes,
                        target=target, init=None if init is None else str(init))

    def advance(step: int, loss: float) -> None:
        if step % 50 == 0 or step == steps:
            typer.echo(f"distill: step {step}/{steps} loss {loss:.5f}", err=True)

    summary = distill(teacher, data, out, cfg, resume, advance)
    typer.echo(f"distilled {summary['steps']} steps in {summary['wall_time_s']:.0f} s "
               f"({summary['student_parameters']} U-Net parameters, the teacher's "
               f"{summary['teacher_parameters']}); best {summary['best_eval_trace']:.4g} "
               f"-> {out}/best")



@train_app.command("improve")
@with_scenario_options
def train_improve_cmd(
    init: Path = typer.Option(..., help="the policy to improve (a noise-predicting "
                              "checkpoint, e.g. checkpoints/aid-ddim)"),
    out: Path = typer.Option(..., help="run directory (round_N/, rounds.jsonl); resumable"),
    expert: str = typer.Option("shoot@candidates=256", help="the search whose choices are "
                               "cloned; {policy} stands for the current round's checkpoint, "
                               "e.g. 'aid-ddim:{policy}@candidates=256'"),
    rounds: int = typer.Option(2, min=1, help="rounds at most (stops at the first that does "
                               "not improve validation)"),
    episodes: int = typer.Option(200, min=2, help="expert episodes a round"),
    elite: int = typer.Option(0, min=0, help="also clone the search's E best planned paths "
                              "of each decision (a shoot expert's), beside the walked one"),
    first_seed: int = typer.Option(5000, help="round r collects seeds from first_seed + "
                                   "(r - 1) * episodes (policy-improvement range 5000-9999)"),
    agents: int = typer.Option(3, min=1, help="team size"),
    workers: int = typer.Option(2, min=1, help="collection worker processes"),
    preset: str = typer.Option("cpu", help="model size of --init: cpu, reference or tiny"),
    bc_steps: int = typer.Option(1000, min=1, help="behaviour-cloning steps a round"),
    bc_batch: int = typer.Option(128, min=1, help="observations a step"),
    bc_lr: float = typer.Option(1e-4, help="peak learning rate (a fine-tune of --init)"),
    validation_seeds: str = typer.Option("100-139", help="seeds each round is scored on "
                                         "(100-199)"),
    planning: Optional[str] = typer.Option(None, help="planning settings of the rounds' "
                                           "checkpoints [default: --init's]"),
    threads: int = typer.Option(2, min=1, help="torch threads"),
    max_minutes: Optional[float] = typer.Option(None, help="start no round after this many "
                                                "minutes"),
    scenario_overrides: dict = None,
):
    """Policy improvement by search: clone a search's choices into the network, a round at a
    time, while validation improves."""
    import torch

    from agent_node.policy.checkpoint import CheckpointError, load_checkpoint
    from trainer.bc import PRESETS
    from trainer.improve import ImproveConfig, improve, round_seeds

    if preset not in PRESETS:
        raise bad("--preset", f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    try:
        start = load_checkpoint(init)
    except CheckpointError as e:
        raise bad("--init", str(e)) from None
    if start.config != PRESETS[preset]():
        raise bad("--init", f"{init} is not a checkpoint of preset {preset!r}")
    if start.config.prediction != "eps":
        raise bad("--init", f"{init} is a one-step student; improve its noise-predicting "
                  "teacher and distil again")
    planner_list(expert.replace("{policy}", str(init)), "--expert")
    seed_list = seeds_option(validation_seeds, "--validation-seeds")
    warn_seed_range(seed_list, range(100, 200), "validation")
    plan_cfg = planning_option(planning, "--planning")
    sc = make_scenario(scenario_overrides, agents)
    cfg = ImproveConfig(expert=expert, rounds=rounds, episodes=episodes, elite=elite,
                        first_seed=first_seed,
                        workers=workers, preset=preset, bc_steps=bc_steps, bc_batch=bc_batch,
                        bc_lr=bc_lr, validation_seeds=seed_list, planning=plan_cfg,
                        max_minutes=max_minutes)
    try:
        round_seeds(cfg, rounds)
    except ValueError as e:
        raise bad("--first-seed", str(e)) from None
    torch.set_num_threads(threads)
    try:
        result = improve(init, out, sc, cfg, log=lambda m: typer.echo(m, err=True))
    except ValueError as e:
        raise bad("--out", str(e)) from None
    typer.echo(f"improved {len(result['rounds'])} rounds; best policy {result['checkpoint']}")

@train_app.command("states")
@with_scenario_options
def train_states_cmd(
    planner: str = typer.Option("aid", help="the learned planner whose decisions are recorded"),
    agents: int = typer.Option(3, min=1, help="team size"),
    seeds: str = typer.Option("6000-6099", help="fine-tuning seeds (5000-9999)"),
    every: int = typer.Option(1, min=1, help="keep every N-th decision"),
    out: Path = typer.Option(..., help="the .npz file to write"),
    threads: int = typer.Option(1, min=1, help="torch threads"),
    scenario_overrides: dict = None,
):
    """Record decision states (belief, peers' plans, the encoder's condition) for
    `aid train reward`."""
    import torch

    from agent_node.planners import make_planner
    from trainer.reward import collect_states

    planner_list(planner, "--planner")
    if not hasattr(make_planner(planner), "policy"):
        raise bad("--planner", f"{planner} is not a learned planner (no network to record "
                  "the condition of)")
    seed_list = seeds_option(seeds)
    warn_seed_range(seed_list, range(5000, 10000), "fine-tuning")
    if out.suffix != ".npz":
        raise bad("--out", f"{out} should end in .npz")
    torch.set_num_threads(threads)
    sc = make_scenario(scenario_overrides, agents)
    path = collect_states(planner, agents, seed_list, out, every, sc.model_dump(),
                          progress=lambda s: typer.echo(f"states: seed {s}", err=True))
    typer.echo(f"wrote {path}")


@train_app.command("reward")
def train_reward_cmd(
    init: Path = typer.Option(..., help="a one-call checkpoint (prediction x0, sampler "
                              "direct), e.g. checkpoints/aid"),
    states: list[Path] = typer.Option(..., help="decision states from `aid train states` "
                                      "(repeat the flag for several files)"),
    out: Path = typer.Option(..., help="output directory (best/, last/, train_log.csv)"),
    steps: int = typer.Option(1500, min=1, help="optimizer steps"),
    batch: int = typer.Option(16, min=1, help="decisions a step"),
    candidates: int = typer.Option(32, min=2, help="proposals a decision"),
    lr: float = typer.Option(3e-4, help="AdamW learning rate (after a linear warm-up)"),
    best_weight: float = typer.Option(0.5, min=0.0, max=1.0, help="weight of the proposals' "
                                      "soft best in the loss (the rest: their mean)"),
    train_encoder: bool = typer.Option(True, help="train the encoder too (from the "
                                       "recorded frames); --no-train-encoder keeps it"),
    eval_every: int = typer.Option(250, min=1, help="steps between evaluations"),
    eval_seeds: str = typer.Option("100-119", help="validation seeds (100-199); 'none': "
                                   "no episodes, only the held-out decisions"),
    eval_agents: int = typer.Option(3, min=1, help="team size of the validation episodes"),
    threads: int = typer.Option(1, min=1, help="torch threads"),
    cache_gb: float = typer.Option(4.0, min=0.0, help="memory for conditioned decision "
                                   "states kept between steps (the rest are rebuilt)"),
    max_minutes: Optional[float] = typer.Option(None, help="stop after this many minutes"),
):
    """Fine-tune a one-call proposer through the score itself (reward backpropagation):
    its proposals for recorded decisions, walked and scored in torch, lowered directly."""
    import torch

    from agent_node.policy.checkpoint import CheckpointError, load_checkpoint
    from trainer.reward import RewardConfig, train_reward

    try:
        start = load_checkpoint(init)
    except CheckpointError as e:
        raise bad("--init", str(e)) from None
    if start.config.prediction != "x0" or start.planning.sampler != "direct":
        raise bad("--init", f"{init} does not propose in one call (prediction x0, sampler "
                  "direct); distil it first (`aid train distill --target chain`)")
    for f in states:
        if not f.is_file():
            raise bad("--states", f"{f} is not a file (write one with `aid train states`)")
    seed_list = [] if eval_seeds == "none" else seeds_option(eval_seeds, "--eval-seeds")
    if seed_list:
        warn_seed_range(seed_list, range(100, 200), "validation")
    torch.set_num_threads(threads)
    cfg = RewardConfig(steps=steps, batch=batch, candidates=candidates, lr=lr,
                       best_weight=best_weight, train_encoder=train_encoder,
                       eval_every=eval_every, eval_seeds=seed_list, eval_agents=eval_agents,
                       cache_gb=cache_gb, max_minutes=max_minutes)

    def advance(row: dict) -> None:
        typer.echo("reward: " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else
                                          f"{k} {v}" for k, v in row.items()), err=True)

    try:
        summary = train_reward(init, states, out, cfg, advance)
    except ValueError as e:
        raise bad("--states", str(e)) from None
    typer.echo(f"reward: {summary['steps']} steps in {summary['wall_time_s']:.0f} s on "
               f"{summary['states']} decisions; best validation trace "
               f"{summary['best_val_trace']:.4g} -> {out}/best")


@train_app.command("dppo")
@with_scenario_options
def train_dppo_cmd(
    init: Optional[Path] = typer.Option(None, help="behaviour-cloned checkpoint to fine-tune"),
    out: Path = typer.Option(..., help="run directory (last/, best/, train_log.csv, "
                             "curves.png, train_state.pt)"),
    workers: int = typer.Option(2, min=0, help="rollout worker processes spawned here "
                                "(0: only workers started by hand with --connect)"),
    resume: bool = typer.Option(False, help="continue the run in OUT after a stop or crash"),
    connect: Optional[str] = typer.Option(None, help="join this router (tcp/HOST:PORT) "
                                          "instead of starting one"),
    credentials: Optional[Path] = typer.Option(None, help="with --connect: the trainer's "
                                               "login there (DIR/trainer.json of its security "
                                               "directory; the workers use DIR's worker-<slot>"
                                               ".json)"),
    port: str = typer.Option("7447", help="router port on 127.0.0.1; 0 or auto: a free one"),
    run_name: Optional[str] = typer.Option(None, "--run", help="run name in the keys "
                                           "aid/train/<run>/ [default: OUT's name]"),
    scale: str = typer.Option("cpu", help="preset: cpu (6 episodes, 4 epochs, 150 iterations, "
                              "actor lr 2e-4, clip 0.005-0.05, shaped reward) or reference "
                              "(50, 10, 500, 1e-5, 0.001-0.01, terminal)"),
    iterations: Optional[int] = typer.Option(None, min=1,
                                             help="total iterations (default: --scale's)"),
    episodes_per_iter: Optional[int] = typer.Option(None, min=1, help="team episodes an "
                                                    "iteration (default: --scale's)"),
    epochs: Optional[int] = typer.Option(None, min=1,
                                         help="PPO epochs an iteration (default: --scale's)"),
    minibatch: Optional[int] = typer.Option(None, min=1,
                                            help="decisions a minibatch (default: --scale's)"),
    agents: int = typer.Option(3, min=1, help="team size"),
    eval_every: int = typer.Option(10, min=0, help="iterations between evaluations"),
    eval_seeds: str = typer.Option("100-129", help="validation seeds (100-199); 'none': skip"),
    max_minutes: Optional[float] = typer.Option(None, help="stop after this many minutes"),
    actor_lr: Optional[float] = typer.Option(None, help="learning rate of the fine-tuned "
                                             "denoiser (default: --scale's)"),
    critic_lr: float = typer.Option(1e-4, help="learning rate of the critic"),
    critic_warmup: int = typer.Option(2, min=0, help="iterations with the actor frozen"),
    std_floor: float = typer.Option(0.1, help="sampling and log-prob std floor"),
    floor_units: str = typer.Option("model", help="model: the floor in normalised action "
                                    "units (DPPO's; 0.1 = 0.01 raw); raw: in world units "
                                    "(0.1 = the reference's, 1.0 in model units)"),
    logprob_elements: str = typer.Option("executed", help="executed (the T_a=2 executed "
                                         "waypoints) or all (8)"),
    train_encoder: bool = typer.Option(False, help="also fine-tune a copy of the encoder"),
    reward: Optional[str] = typer.Option(None, help="terminal (r_f at each agent's last "
                                         "decision, the reference) or shaped (the same sum, "
                                         "paid per decision as the team trace falls) "
                                         "(default: --scale's)"),
    clip_base: Optional[float] = typer.Option(None, help="PPO clip of the noisiest "
                                              "fine-tuned step (default: --scale's)"),
    clip_final: Optional[float] = typer.Option(None, help="PPO clip of the step that outputs "
                                               "the action (default: --scale's)"),
    target_kl: Optional[float] = typer.Option(None, help="skip the rest of an iteration's "
                                              "minibatches once one's approx-KL exceeds this"),
    threads: int = typer.Option(2, min=1, help="torch threads of the trainer"),
    plot_only: bool = typer.Option(False, help="only redraw OUT/curves.png from the log"),
    scenario_overrides: dict = None,
):
    """DPPO fine-tuning of the last denoising steps: a trainer and rollout workers on zenoh."""
    from trainer.dppo.run import SCALES, TrainError, make_config, train_dppo

    if plotted_only(out, plot_only):
        return
    seed_list, port_n = common_options(scale, SCALES, eval_seeds, connect, port)
    if init is None:
        raise bad("--init", "give the behaviour-cloned checkpoint to fine-tune")
    planner_list(f"diffusion:{init}", "--init")  # a loadable checkpoint, or say why not
    try:
        cfg = make_config(init, out, make_scenario(scenario_overrides, agents), scale,
                          iterations=iterations, episodes_per_iter=episodes_per_iter,
                          epochs=epochs, minibatch=minibatch, actor_lr=actor_lr,
                          reward=reward, clip_base=clip_base, clip_final=clip_final,
                          critic_lr=critic_lr, critic_warmup=critic_warmup,
                          std_floor=std_floor, floor_units=floor_units,
                          logprob_elements=logprob_elements, train_encoder=train_encoder,
                          target_kl=target_kl, workers=workers, run=run_name, port=port_n,
                          connect=connect, eval_every=eval_every, eval_seeds=seed_list,
                          max_minutes=max_minutes, resume=resume, threads=threads)
    except TrainError as e:
        raise bad(e.param, str(e)) from None
    if credentials is not None:
        if connect is None:
            raise bad("--credentials", "a login is for another's router: give --connect")
        cfg.credentials = credentials
    run_trainer("dppo", lambda: train_dppo(cfg, typer.echo), out, connect)

from launcher.commands.train_ppo import train_ppo_cmd  # noqa: E402  (IntentMAIPP's PPO)

train_app.command("ppo")(with_scenario_options(train_ppo_cmd))
