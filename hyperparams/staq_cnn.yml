# StaQ with CnnPolicy on MinAtar (RL-Zoo format): the paper's MinAtar column (Table 5) with a conv
# network instead of the paper's 256 x 2 MLP on the flattened grid. Not in the paper. Use with
#     python -m rl_zoo3.train --algo staq --env MinAtar/Breakout-v1 --conf-file hyperparams/staq_cnn.yml
# CnnPolicy takes staq_sb3.torch_layers.MinAtarCNN for MinAtar's 10x10xC grids: the MinAtar paper's
# network (Young & Tian 2019: one 3x3 conv with 16 channels, a 128-unit layer, then the Q head; hence
# net_arch []). Every other value is the MinAtar entry of staq.yml (Table 5, column MinAtar).
MinAtar/Asterix-v1: &minatar-cnn
  n_timesteps: !!float 5e6
  policy: 'CnnPolicy'                     # MinAtarCNN (not in Table 5)
  policy_kwargs: "dict(net_arch=[])"      # MinAtar paper: conv 16 -> 128 -> actions
  env_wrapper:
    - staq_sb3.envs.PaperTimeLimit:
        max_episode_steps: 5000           # App. H: time limit of 5000 steps in all environments
  gamma: 0.99                             # Table 5
  memory_size: 300                        # Table 5
  policy_update_interval: 5000            # Table 5
  target_agg: 'mean'                      # Table 5
  target_update_interval: 200             # Table 5
  epsilon: 0.05                           # Table 5
  reward_scale: 200.0                     # Table 5 (MinAtar)
  kl_weight: 20.0                         # Table 5
  ent_weight_initial: 2.0                 # Table 5
  ent_weight_final: 0.4                   # Table 5
  ent_decay_steps: 1000000                # Table 5 (MinAtar)
  learning_rate: !!float 1e-4             # Table 5
  buffer_size: 50000                      # Table 5
  batch_size: 256                         # Table 5
  train_freq: 1                           # as staq.yml (SPEC Sec. 6)
  gradient_steps: 1                       # as staq.yml
  behavior: 'epsilon_softmax'             # paper Sec. 6
  weight_correction: true                 # paper Eq. 13-14
  target_estimate: 'sample'               # paper Sec. 6

MinAtar/Breakout-v1:
  <<: *minatar-cnn

MinAtar/Freeway-v1:
  <<: *minatar-cnn

MinAtar/Seaquest-v1:
  <<: *minatar-cnn

MinAtar/SpaceInvaders-v1:
  <<: *minatar-cnn
