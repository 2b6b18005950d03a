"""ReBAL: an LSTM dynamics model whose hidden state, carried along the real trajectory, adapts it to the
current physics (Nagabandi et al., ICLR 2019), planned with random shooting.

    python recipes/rebal.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [options.<name>=value ...]

Composition: the recurrent model (``ReBALDynamics``, an LSTM), its truncated-BPTT loss (``ReBALLoss``), the state
tracker (``ReBALStateTracker``) that carries each env's hidden state along its real trajectory, with its primer
appended to every env, the planner, the policy tracker -> planner; each iteration collects whole episodes with a
TorchRL ``Collector`` (inside ``collect``), extends the replay buffer, fits, and evaluates on the train / moderate /
extreme corners. The run directory, resume, logging and checkpoints are the package's ``Run``.
Values: recipes/config/rebal.yaml + common.yaml (checked by ``torchrl_cadm.training.config``).
"""

import torch

from torchrl_cadm.data import make_replay_buffer
from torchrl_cadm.envs import get_task, make_env
from torchrl_cadm.methods import MethodParts, build_planner, make_policy
from torchrl_cadm.modules.rebal import ReBALDynamics, ReBALStateTracker
from torchrl_cadm.objectives.rebal_loss import ReBALLoss
from torchrl_cadm.training import collect, evaluate, fit_model, make_eval_env
from torchrl_cadm.training.cli import hydra_main
from torchrl_cadm.training.collection import append_transforms, renumber_trajectories, set_episode_length
from torchrl_cadm.training.harness import MODEL_BASED, Run, parameters

METHOD = "rebal"


def build(task, cfg) -> MethodParts:
    """The recurrent model, its loss, the policy (the state tracker, then the planner), the tracker's primer."""
    o, device = cfg["options"], torch.device(cfg["device"])
    model = ReBALDynamics(task, hidden_size=int(o["hidden_size"]))
    loss = ReBALLoss(model, bptt_length=int(o["bptt_length"]), burn_in=int(o["burn_in"]))
    tracker = ReBALStateTracker(model)
    # the tracker's state (its group and the "context" copy) is recomputed at test time and the loss starts from
    # zeros: the buffer does not keep it
    state = {(k,) if isinstance(k, str) else tuple(k[:1]) for k in (model.key("hidden"), model.key("cell"))}
    modules = {"world_model": model}  # the checkpoint name
    for module in (model, loss, tracker):
        module.to(device)
    planner = build_planner(model, task, cfg["planner"], device=device)
    return MethodParts(modules=modules, loss=loss, world_model=model, encoder=tracker,
                       policy=make_policy(tracker, planner),
                       env_transforms=lambda: [tracker.make_tensordict_primer()],
                       exclude_keys=(*state, *(("next", *k) for k in state), "context"))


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
        train_env = append_transforms(train_env, parts.env_transforms)  # the tracker's recurrent-state primer
        eval_env, layout = None, None
        if p["eval_episodes_per_corner"] > 0:  # the train / moderate / extreme corners, a fixed seed
            eval_env, layout = make_eval_env(task, p["eval_regimes"], p["eval_episodes_per_corner"],
                                             history_length=m["history_length"], device=cfg["device"])
            set_episode_length(eval_env, steps)
            eval_env = append_transforms(eval_env, parts.env_transforms)
        run.close_at_end(train_env, eval_env)
        run.progress_bar(p["iterations"])
        for it in run.iterations(p["iterations"]):  # resumed: from the iteration after the checkpoint's
            random_actions = it == 0 and bool(p["random_first_iteration"])
            with run.phase("collect", f"collect ({'random' if random_actions else 'planner'})"):
                data, returns = collect(train_env, None if random_actions else parts.policy,
                                        p["episodes_per_iteration"], seed=cfg["seed"] * 100_003 + it,
                                        exclude_keys=parts.exclude_keys)  # the state is recomputed, not stored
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
