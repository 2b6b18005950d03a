"""ReBAL: an LSTM dynamics model whose hidden state, carried along the real trajectory, adapts it to the
current physics (Nagabandi et al., ICLR 2019), planned with random shooting.

Run: ``python recipes/rebal.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [options.<name>=value ...]``
(config: recipes/config/rebal.yaml + common.yaml; the method: torchrl_cadm.methods.meta_rl).
"""

from torchrl_cadm.training.cli import hydra_main

main = hydra_main("rebal", __file__)

if __name__ == "__main__":
    main()
