"""The iteration loop every recipe shares: collect, fit, evaluate, log, checkpoint.

One iteration (the paper's protocol, sizes from the config):

1. collect ``episodes_per_iteration`` complete episodes with a TorchRL
   :class:`~torchrl.collectors.Collector` over ``make_env(task, regime="train")``: random actions in
   iteration 0, then the method's policy (context encoder, then planner);
2. extend the replay buffer (trajectory ids made unique across iterations) and ``fit_model`` on all of it;
3. evaluate on the train / moderate / extreme corners with a fixed evaluation seed, every episode of
   every regime batched into one planner call per step;
4. log (TorchRL loggers), write ``results.json`` and the learning curve, checkpoint atomically.

Every iteration depends only on the models, optimizer, buffer, RNG states and iteration number (the
collection env is reseeded from the run seed and the iteration), so ``resume=<run dir>`` continues a run
exactly where its last checkpoint left it. Ctrl-C stops after writing the results of the completed
iterations; the last checkpoint stays valid.

Example:
    >>> results = train({"task": "pendulum", "method": "vanilla_dm", "preset": "tiny",
    ...                  "progress": False})                                    # doctest: +SKIP
    >>> results["summary"]["final"]["returns"]["train"]["mean"]                 # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import torch

from torchrl_cadm.training.collection import append_transforms, collect, renumber_trajectories, set_episode_length
from torchrl_cadm.training.harness import MODEL_BASED, Run, parameters


def train(cfg: Mapping | None = None, *, argv: Sequence[str] | None = None, explicit: set[str] | None = None,
          recipe_method: str | None = None, hooks: Sequence[Callable[[dict], None]] = (),
          verbose: bool = True) -> dict:
    """Run (or resume) one recipe: the config is validated before any env, model or file is made.

    Args:
        cfg: a recipe config (see :mod:`torchrl_cadm.training.config`); ``resume=<run dir>`` continues that
            run with its saved config (only ``protocol.iterations``, ``progress`` and ``logger`` may change).
        argv: the command line recorded in ``results.json`` (default ``sys.argv``).
        explicit: the keys given explicitly (see :meth:`~torchrl_cadm.training.harness.Run.start`).
        recipe_method: the method of the recipe running it (a resume of another method's run is refused).
        hooks: called with each iteration's record after its checkpoint (tests use one to interrupt).
        verbose: print the protocol note and the final table.

    Returns:
        the content of ``results.json`` (``status`` is ``"complete"`` or ``"interrupted"``; ``"running"`` in the
        file while the run goes on).
    """
    from torchrl_cadm.data import make_replay_buffer
    from torchrl_cadm.envs import get_task, make_env
    from torchrl_cadm.methods import get_method
    from torchrl_cadm.training.evaluate import evaluate, make_eval_env
    from torchrl_cadm.training.fit import fit_model

    with Run.start(cfg, kind=MODEL_BASED, recipe_method=recipe_method, argv=argv, explicit=explicit, hooks=hooks,
                   verbose=verbose) as run:
        cfg = run.cfg
        p, m = cfg["protocol"], cfg["model"]
        task = get_task(cfg["task"])
        spec = get_method(cfg["method"])
        parts = spec.build(spec, task, cfg)
        optimizer = torch.optim.Adam(parameters(*parts.modules.values(), parts.loss), lr=float(p["lr"]))
        steps = run.episode_length
        capacity = p["iterations"] * p["episodes_per_iteration"] * steps + 1
        buffer = make_replay_buffer(capacity, segment_length=m["future_length"], batch_size=p["batch_size"])
        next_traj = run.restore(modules=parts.modules, optimizer=optimizer, buffer=buffer).get("next_traj_id", 0)

        collect_env = make_env(task, "train", num_envs=p["num_envs"], seed=cfg["seed"], device=cfg["device"],
                               history_length=m["history_length"])
        set_episode_length(collect_env, steps)
        collect_env = append_transforms(collect_env, parts.env_transforms)
        eval_env, layout = None, None
        if p["eval_episodes_per_corner"] > 0:
            eval_env, layout = make_eval_env(task, p["eval_regimes"], p["eval_episodes_per_corner"],
                                             history_length=m["history_length"], device=cfg["device"])
            set_episode_length(eval_env, steps)
            eval_env = append_transforms(eval_env, parts.env_transforms)
        run.close_at_end(collect_env, eval_env)
        run.progress_bar(p["iterations"], initial=0 if run.iteration is None else run.iteration + 1)

        for it in run.iterations(p["iterations"]):
            random_actions = it == 0 and bool(p["random_first_iteration"])
            with run.phase("collect", f"collect ({'random' if random_actions else 'planner'})"):
                data, returns = collect(collect_env, None if random_actions else parts.policy,
                                        p["episodes_per_iteration"], seed=cfg["seed"] * 100_003 + it,
                                        exclude_keys=parts.exclude_keys)
                data, next_traj = renumber_trajectories(data, next_traj)
                buffer.extend(data)
            with run.phase("fit"):
                fit = fit_model(parts.loss, buffer, epochs=p["epochs"], batch_size=p["batch_size"],
                                optimizer=optimizer, valid_fraction=float(p["valid_fraction"]),
                                segment_length=m["future_length"], batch_unit=p["batch_unit"],
                                precision=p["fit_precision"])
            with run.phase("eval"):
                evaluation = None
                if eval_env is not None and (it % p["eval_every"] == 0 or it == p["iterations"] - 1):
                    evaluation = evaluate(eval_env, layout, parts.policy, seed=p["eval_seed"], max_steps=steps,
                                          on_step=run.step_callback("eval", steps))
            run.end_iteration(it, random_actions=random_actions, frames=len(buffer), collect_returns=returns,
                              fit=fit, evaluation=evaluation, modules=parts.modules, optimizer=optimizer,
                              buffer=buffer, extra={"next_traj_id": next_traj})
    return run.results()
