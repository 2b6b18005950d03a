"""Vanilla DM: one deterministic dynamics model, no context.

Run: ``python recipes/vanilla_dm.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [key=value ...]``
(config: recipes/config/vanilla_dm.yaml + common.yaml; the loop: torchrl_cadm.training.loop.train).
"""

from torchrl_cadm.training.cli import hydra_main

main = hydra_main("vanilla_dm", __file__)

if __name__ == "__main__":
    main()
