"""PE-TS + CaDM: a 5-member probabilistic ensemble with trajectory sampling, each member with its own
CaDM context encoder, trained with the forward + backward prediction loss.

Run: ``python recipes/cadm_pets.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [key=value ...]``
(config: recipes/config/cadm_pets.yaml + common.yaml; the loop: torchrl_cadm.training.loop.train).
"""

from torchrl_cadm.training.cli import hydra_main

main = hydra_main("cadm_pets", __file__)

if __name__ == "__main__":
    main()
