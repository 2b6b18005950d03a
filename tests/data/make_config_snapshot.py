"""Write ``config_snapshot.json``: what the config functions return for every method, task and preset.

The snapshot holds, for each case, its input and either the resolved config with its departures or the
``ValueError`` text:

- ``model_based``: ``resolve_config({"task", "method", "preset"})`` for every registered method x task x preset,
  then ``paper_departures`` of the result, and some override cases (user values, ``None`` values, errors);
- ``ppo``: ``resolve_ppo_config({"method", "env": {"task"}})`` for every PPO method x task, then
  ``ppo_departures``, and some override cases;
- ``structural_departures``: ``structural_departures(method)`` for every method.

``tests/test_config_snapshot.py`` recomputes every case and compares. Run this once, from the repository root, to
write the file::

    python tests/data/make_config_snapshot.py
"""

from __future__ import annotations

import json
import os

HERE = os.path.dirname(os.path.abspath(__file__))
SNAPSHOT = os.path.join(HERE, "config_snapshot.json")

#: user configs beyond the grid: values over a preset, ``None`` meaning "the preset's value", errors
MODEL_BASED_OVERRIDES = {
    "defaults (empty config)": {},
    "paper planner candidates and elites": {"preset": "paper", "planner": {"candidates": 7, "elites": 3}},
    "grbal tiny options.inner_steps": {"method": "grbal", "preset": "tiny", "options": {"inner_steps": 2}},
    "rebal paper protocol.batch_size": {"method": "rebal", "preset": "paper", "protocol": {"batch_size": 64}},
    "pets tiny model.ensemble_size 3 (error)": {"method": "pets", "preset": "tiny", "model": {"ensemble_size": 3}},
    "tiny protocol.max_episode_steps None": {"preset": "tiny", "protocol": {"max_episode_steps": None}},
    "tiny future_length over the episode with max_episode_steps None (error)": {
        "preset": "tiny", "model": {"future_length": 500}, "protocol": {"max_episode_steps": None}},
    "ant cpu planner.type auto": {"task": "ant", "preset": "cpu", "planner": {"type": "auto"}},
    "halfcheetah paper planner.type rs": {"task": "halfcheetah", "method": "vanilla_dm", "preset": "paper",
                                          "planner": {"type": "rs"}},
    "cpu nested None values": {"method": "vanilla_dm", "preset": "cpu", "model": {"hidden": None, "future_length": 5},
                               "planner": {"horizon": None, "candidates": 50}},
    "tiny planner.elites over candidates (error)": {"preset": "tiny", "planner": {"elites": 9}},
    "unknown top-level key (error)": {"colour": "red"},
    "unknown protocol key (error)": {"protocol": {"epochz": 3}},
    "unknown planner key (error)": {"planner": {"candidate": 7}},
    "hydra key dropped": {"hydra": {"job": {"name": "x"}}, "preset": "tiny", "task": "cartpole"},
}

PPO_OVERRIDES = {
    "defaults (empty config)": {},
    "stacked_ppo cartpole paper frames": {"method": "stacked_ppo", "env": {"task": "cartpole"},
                                          "collector": {"total_frames": 500_000}},
    "ppo_cadm without cadm_run_dir (error)": {"method": "ppo_cadm"},
    "unknown optim key (error)": {"optim": {"lrr": 1e-3}},
    "frames_per_batch not a multiple of num_envs (error)": {"env": {"num_envs": 3}},
}


def _outcome(resolve, departures, cfg: dict) -> dict:
    try:
        resolved = resolve(cfg)
    except ValueError as err:
        return {"error": str(err)}
    return {"config": resolved, departures.__name__: departures(resolved)}


def model_based_outcome(cfg: dict) -> dict:
    """``{"config", "paper_departures"}`` of ``resolve_config(cfg)``, or ``{"error": <its ValueError text>}``."""
    from torchrl_cadm.training.config import paper_departures, resolve_config

    return _outcome(resolve_config, paper_departures, cfg)


def ppo_outcome(cfg: dict) -> dict:
    """``{"config", "ppo_departures"}`` of ``resolve_ppo_config(cfg)``, or ``{"error": <its ValueError text>}``."""
    from torchrl_cadm.modelfree.config import ppo_departures, resolve_ppo_config

    return _outcome(resolve_ppo_config, ppo_departures, cfg)


OUTCOMES = {"model_based": model_based_outcome, "ppo": ppo_outcome}


def grid_inputs() -> dict[str, dict[str, dict]]:
    """``{kind: {case name: input}}`` for every registered method x task (x preset for the model-based ones)."""
    from torchrl_cadm.envs import task_names
    from torchrl_cadm.modelfree.conditioning import CONDITIONINGS
    from torchrl_cadm.training.config import PRESETS
    from torchrl_cadm.methods import method_names

    model_based = {f"{m} {t} {p}": {"task": t, "method": m, "preset": p}
                   for m in method_names() for t in task_names() for p in PRESETS}
    ppo = {}
    for m in CONDITIONINGS:
        for t in task_names():
            cfg = {"method": m, "env": {"task": t}}
            if m == "ppo_cadm":  # any existing directory passes validation; the encoder is loaded at build time
                cfg["context"] = {"cadm_run_dir": "."}
            ppo[f"{m} {t}"] = cfg
    return {"model_based": model_based, "ppo": ppo}


def snapshot() -> dict:
    from torchrl_cadm.training.config import structural_departures
    from torchrl_cadm.methods import method_names

    grid = grid_inputs()
    inputs = {"model_based": {**grid["model_based"], **{f"override: {k}": v for k, v in MODEL_BASED_OVERRIDES.items()}},
              "ppo": {**grid["ppo"], **{f"override: {k}": v for k, v in PPO_OVERRIDES.items()}}}
    out = {kind: {name: {"input": cfg, **OUTCOMES[kind](cfg)} for name, cfg in cases.items()}
           for kind, cases in inputs.items()}
    out["structural_departures"] = {m: structural_departures(m) for m in method_names()}
    return out


def main() -> None:
    with open(SNAPSHOT, "w") as f:
        json.dump(snapshot(), f, indent=1, sort_keys=True)
        f.write("\n")
    print(f"wrote {SNAPSHOT}")


if __name__ == "__main__":
    main()
