"""GrBAL: an MLP dynamics model meta-trained to adapt with one gradient step on the last M transitions
(Nagabandi et al., ICLR 2019), planned with random shooting.

Run: ``python recipes/grbal.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [options.<name>=value ...]``
(config: recipes/config/grbal.yaml + common.yaml; the method: torchrl_cadm.methods.meta_rl).
"""

from torchrl_cadm.training.cli import hydra_main

main = hydra_main("grbal", __file__)

if __name__ == "__main__":
    main()
