# SB3 DQN with a conv network on MinAtar (RL-Zoo format): the MinAtar column of dqn.yml (paper Table 8)
# with the MinAtar paper's network instead of Table 8's 128 x 2 MLP on the flattened grid. Not in the
# paper: the DQN side of the CnnPolicy vs MlpPolicy comparison (hyperparams/staq_cnn.yml is StaQ's). Use with
#     python -m rl_zoo3.train --algo dqn --env MinAtar/Breakout-v1 --conf-file hyperparams/dqn_cnn.yml
# SB3's DQN CnnPolicy defaults to NatureCNN, which does not fit a 10x10 grid, so policy_kwargs names
# staq_sb3.torch_layers.MinAtarCNN (Young & Tian 2019: one 3x3 conv with 16 channels, a 128-unit layer,
# then the Q head: net_arch []). staq_sb3 makes that name visible to RL-Zoo's evaluation of policy_kwargs
# (registered when rl_zoo3 is imported; see staq_sb3/zoo.py). Every other value is dqn.yml's MinAtar entry.
MinAtar/Asterix-v1: &minatar-cnn
  n_timesteps: !!float 5e6
  policy: 'CnnPolicy'                     # MinAtarCNN (not in Table 8)
  policy_kwargs: "dict(features_extractor_class=MinAtarCNN, net_arch=[])"  # MinAtar paper: conv 16 -> 128 -> actions
  env_wrapper:
    - staq_sb3.envs.PaperTimeLimit:
        max_episode_steps: 5000           # App. H: time limit of 5000 steps in all environments
  gamma: 0.99                             # Table 8
  target_update_interval: 8000            # Table 8 (MinAtar)
  exploration_final_eps: 0.1              # Table 8
  exploration_fraction: 0.004             # Table 8: decay steps 20K = 20000 / 5e6
  learning_rate: !!float 5e-5             # Table 8 (MinAtar)
  buffer_size: 1000000                    # Table 8 (MinAtar)
  batch_size: 32                          # Table 8 (MinAtar)
  learning_starts: 20000                  # as dqn.yml (Tables 6-7 "Learning starts")
  train_freq: 4                           # as dqn.yml (SB3 default)
  gradient_steps: 1                       # as dqn.yml (SB3 default)

MinAtar/Breakout-v1:
  <<: *minatar-cnn

MinAtar/Freeway-v1:
  <<: *minatar-cnn

MinAtar/Seaquest-v1:
  <<: *minatar-cnn

MinAtar/SpaceInvaders-v1:
  <<: *minatar-cnn
