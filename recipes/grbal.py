"""GrBAL: an MLP dynamics model meta-trained to adapt with one gradient step on the last M transitions
(Nagabandi et al., ICLR 2019), planned with random shooting.

    python recipes/grbal.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [options.<name>=value ...]

Composition: the meta-trained model (``GrBALDynamics``), its MAML loss (``GrBALLoss``), the history packer
(``GrBALHistoryPacker``) that hands the planner each env's last M real transitions, the planner (it adapts the
weights per env every step), the policy packer -> planner; each iteration collects whole episodes with a TorchRL
``Collector`` (inside ``collect``), extends the replay buffer, fits, and evaluates on the train / moderate / extreme
corners. The run directory, resume, logging and checkpoints are the package's ``Run``.
Values: recipes/config/grbal.yaml + common.yaml (checked by ``torchrl_cadm.training.config``).
"""

import torch

from torchrl_cadm.data import make_replay_buffer
from torchrl_cadm.envs import get_task, make_env
from torchrl_cadm.methods import MethodParts, build_planner, make_policy
from torchrl_cadm.modules.grbal import GrBALDynamics, GrBALHistoryPacker
from torchrl_cadm.objectives.grbal_loss import GrBALLoss
from torchrl_cadm.training import collect, evaluate, fit_model, make_eval_env
from torchrl_cadm.training.cli import hydra_main
from torchrl_cadm.training.collection import renumber_trajectories, set_episode_length
from torchrl_cadm.training.harness import MODEL_BASED, Run, parameters

METHOD = "grbal"


def build(task, cfg) -> MethodParts:
    """The meta-trained model, its MAML loss, the policy (the history packer, then the adapting planner)."""
    m, o, device = cfg["model"], cfg["options"], torch.device(cfg["device"])
    model = GrBALDynamics(task, hidden=tuple(m["hidden"]), activation=o["activation"], inner_lr=float(o["inner_lr"]),
                          inner_steps=int(o["inner_steps"]), adapt_batch=m["future_length"],
                          history_length=m["history_length"])
    loss = GrBALLoss(model, first_order=bool(o["first_order"]))
    packer = GrBALHistoryPacker(model)
    modules = {"world_model": model}  # the checkpoint name
    for module in (model, loss, packer):
        module.to(device)
    planner = build_planner(model, task, cfg["planner"], device=device)
    return MethodParts(modules=modules, loss=loss, world_model=model, encoder=packer,
                       policy=make_policy(packer, planner))


def main(cfg=None, *, argv=None, explicit=None, hooks=(), verbose=True) -> dict:
    """Run the recipe, or continue a run (``resume=<run dir>``).

    Args:
        cfg: the config: hydra's, or a dict of the values to change (the rest from the config's defaults).
        argv, explicit, hooks, verbose: see :meth:`torchrl_cadm.training.harness.Run.start`.

    Returns:
        the content of ``results.json``.

    Example:
        >>> main({"task": "pendulum", "preset": "tiny", "progress": False})["status"]   # doctest: +SKIP
        'complete'
    """
    with Run.start(cfg, kind=MODEL_BASED, recipe_method=METHOD, argv=argv, explicit=explicit, hooks=hooks,
                   verbose=verbose) as run:  # validated config, run directory, resume checks, seed
        cfg, p, m = run.cfg, run.cfg["protocol"], run.cfg["model"]
        task, steps = get_task(cfg["task"]), run.episode_length
        parts = build(task, cfg)
        optimizer = torch.optim.Adam(parameters(*parts.modules.values(), parts.loss), lr=float(p["lr"]))
        buffer = make_replay_buffer(p["iterations"] * p["episodes_per_iteration"] * steps + 1,
                                    segment_length=m["future_length"], batch_size=p["batch_size"])
        next_traj = run.restore(modules=parts.modules, optimizer=optimizer, buffer=buffer).get("next_traj_id", 0)
        train_env = make_env(task, "train", num_envs=p["num_envs"], seed=cfg["seed"], device=cfg["device"],
                             history_length=m["history_length"])
        set_episode_length(train_env, steps)
        eval_env, layout = None, None
        if p["eval_episodes_per_corner"] > 0:  # the train / moderate / extreme corners, a fixed seed
            eval_env, layout = make_eval_env(task, p["eval_regimes"], p["eval_episodes_per_corner"],
                                             history_length=m["history_length"], device=cfg["device"])
            set_episode_length(eval_env, steps)
        run.close_at_end(train_env, eval_env)
        run.progress_bar(p["iterations"])
        for it in run.iterations(p["iterations"]):  # resumed: from the iteration after the checkpoint's
            random_actions = it == 0 and bool(p["random_first_iteration"])
            with run.phase("collect", f"collect ({'random' if random_actions else 'planner'})"):
                data, returns = collect(train_env, None if random_actions else parts.policy,
                                        p["episodes_per_iteration"], seed=cfg["seed"] * 100_003 + it)
                data, next_traj = renumber_trajectories(data, next_traj)
                buffer.extend(data)
            with run.phase("fit"):
                fit = fit_model(parts.loss, buffer, epochs=p["epochs"], batch_size=p["batch_size"],
                                optimizer=optimizer, valid_fraction=float(p["valid_fraction"]),
                                segment_length=m["future_length"], batch_unit=p["batch_unit"],
                                precision=p["fit_precision"])
            with run.phase("eval"):
                evaluation = (evaluate(eval_env, layout, parts.policy, seed=p["eval_seed"], max_steps=steps,
                                       on_step=run.step_callback("eval", steps)) if run.eval_due(it) else None)
            run.end_iteration(it, random_actions=random_actions, frames=len(buffer), collect_returns=returns,
                              fit=fit, evaluation=evaluation, modules=parts.modules, optimizer=optimizer,
                              buffer=buffer, extra={"next_traj_id": next_traj})  # log, checkpoint, hooks
    return run.results()


if __name__ == "__main__":
    hydra_main(METHOD, __file__, main)()  # bad config: exit 2; Ctrl-C: exit 130 after saving
