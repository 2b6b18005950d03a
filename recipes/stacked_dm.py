"""Stacked DM: one deterministic dynamics model whose input includes the raw last K transitions.

Run: ``python recipes/stacked_dm.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [key=value ...]``
(config: recipes/config/stacked_dm.yaml + common.yaml; the loop: torchrl_cadm.training.loop.train).
"""

from torchrl_cadm.training.cli import hydra_main

main = hydra_main("stacked_dm", __file__)

if __name__ == "__main__":
    main()
