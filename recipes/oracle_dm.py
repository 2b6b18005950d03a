"""Oracle DM (ours, not the paper's): one deterministic dynamics model given the true, normalized physics.

It bounds what any learned context can reach (the physics is what a context should identify); compare it with
Vanilla DM (no context) and Vanilla + CaDM (a learned context). The policy reads ``("physics", name)`` from the env,
which a deployed agent cannot: use it for analysis only.

Run: ``python recipes/oracle_dm.py [task=pendulum] [preset=cpu|paper|tiny] [seed=0] [key=value ...]``
(config: recipes/config/oracle_dm.yaml + common.yaml; the loop: torchrl_cadm.training.loop.train).
"""

from torchrl_cadm.training.cli import hydra_main

main = hydra_main("oracle_dm", __file__)

if __name__ == "__main__":
    main()
