"""Vanilla + CaDM: one deterministic dynamics model with a CaDM context encoder and backward model.

Run: ``python recipes/cadm_vanilla.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [key=value ...]``
(config: recipes/config/cadm_vanilla.yaml + common.yaml; the loop: torchrl_cadm.training.loop.train).
"""

from torchrl_cadm.training.cli import hydra_main

main = hydra_main("cadm_vanilla", __file__)

if __name__ == "__main__":
    main()
