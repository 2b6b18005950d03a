"""PPO and its context-conditioned versions (the paper's Table 2): Vanilla PPO, Stacked PPO, PPO + CaDM, PPO + PC.

Run: ``python recipes/ppo.py method=ppo|stacked_ppo|ppo_cadm|ppo_pc env.task=cartpole [collector.total_frames=500000]
[key=value ...]``; PPO + CaDM also needs ``context.cadm_run_dir=<a cadm_vanilla run directory of the same task>``.
(config: recipes/config/ppo.yaml; the loop: torchrl_cadm.modelfree.train.train_ppo.)
"""

from torchrl_cadm.modelfree.train import train_ppo
from torchrl_cadm.training.cli import hydra_main

main = hydra_main("ppo", __file__, train_fn=train_ppo)

if __name__ == "__main__":
    main()
