"""PE-TS: a 5-member probabilistic ensemble with trajectory sampling (Chua et al., 2018), no context.

Run: ``python recipes/pets.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [key=value ...]``
(config: recipes/config/pets.yaml + common.yaml; the loop: torchrl_cadm.training.loop.train).
"""

from torchrl_cadm.training.cli import hydra_main

main = hydra_main("pets", __file__)

if __name__ == "__main__":
    main()
