# DQN (stable-baselines3) on the paper's 14-environment suite (RL-Zoo format).
# Source: paper App. H, Table 8 ("MDQN and DQN hyperparameters, based on Vieillard et al. 2020;
# Ceron & Castro 2021"); columns Classic | MuJoCo | MinAtar. (The paper used its own PyTorch
# (M-)DQN; SB3's DQN is the closest stock implementation.)
# Each family's first entry holds the full configuration (a YAML anchor); the others merge it.
#
# Mapping of Table 8 rows to SB3 DQN arguments:
#   Target update interval -> target_update_interval (hard copy, tau = 1, SB3 default);
#   Epsilon 0.1 -> exploration_final_eps; Decay steps 20K -> exploration_fraction = 20000 / n_timesteps
#   = 20000 / 5e6 = 0.004 (epsilon decays linearly from exploration_initial_eps = 1.0, SB3 default);
#   Architecture / Activation -> policy_kwargs (net_arch, activation_fn=nn.ReLU);
#   Replay capacity -> buffer_size; Batch size -> batch_size. The M-DQN rows are in mdqn.yml.
# OCR of the learning-rate row: "1x1072 | 5x107° | 5x107°". Read as 1x10^-3 (Classic: the value of
#   Ceron & Castro 2021's classic-control DQN, whose 512 x 2 net, batch 128 and target period 100 this
#   column matches) and 5x10^-5 (MuJoCo, MinAtar: M-DQN's Adam step size, Vieillard et al. 2020).
# Not in Table 8:
#   learning_starts: 5000 | 20000 | 20000 -- taken from the "Learning starts" row of Tables 6-7, which
#       has no meaning for PPO/TRPO and presumably is the paper's shared setting for its off-policy
#       baselines (20000 is also Dopamine's min_replay_history with the 8000-step target period).
#   train_freq: 4, gradient_steps: 1 -- SB3 defaults (= Dopamine's update_period 4).
# n_timesteps: 5e6 (paper Sec. 6 / App. E). Every entry applies the paper's 5000-step episode cap
# (App. H), an outer cap that never lengthens an episode.

# === Classic control (Table 8, column "Classic") ===
CartPole-v1: &classic
  n_timesteps: !!float 5e6
  policy: 'MlpPolicy'
  env_wrapper:
    - staq_sb3.envs.PaperTimeLimit:
        max_episode_steps: 5000           # App. H: time limit of 5000 steps in all environments
  gamma: 0.99                             # Table 8: Discount factor 0.99
  target_update_interval: 100             # Table 8: Target update interval 100
  exploration_final_eps: 0.1              # Table 8: Epsilon 0.1
  exploration_fraction: 0.004             # Table 8: Decay steps 20K = 20000 / 5e6
  policy_kwargs: "dict(net_arch=[512, 512], activation_fn=nn.ReLU)"  # Table 8: 512 x 2, ReLU
  learning_rate: !!float 1e-3             # Table 8: Learning rate 1x10^-3 (OCR "1x1072", see header)
  buffer_size: 50000                      # Table 8: Replay capacity 50K
  batch_size: 128                         # Table 8: Batch size 128
  learning_starts: 5000                   # not in Table 8: Tables 6-7 "Learning starts" (see header)
  train_freq: 4                           # not in Table 8: SB3 default
  gradient_steps: 1                       # not in Table 8: SB3 default

Acrobot-v1:
  <<: *classic

LunarLander-v3:                           # LunarLander-v2 in the paper (v3 in current Gymnasium)
  <<: *classic

MountainCar-v0:
  <<: *classic

# === MuJoCo, discretised to 2d+1 actions (Table 8, column "MuJoCo") ===
DiscreteHopper-v4: &mujoco
  <<: *classic
  target_update_interval: 8000            # Table 8: Target update interval 8000
  policy_kwargs: "dict(net_arch=[128, 128], activation_fn=nn.ReLU)"  # Table 8: 128 x 2, ReLU
  learning_rate: !!float 5e-5             # Table 8: Learning rate 5x10^-5 (OCR "5x107°", see header)
  buffer_size: 1000000                    # Table 8: Replay capacity 1M (OCR "IM")
  batch_size: 32                          # Table 8: Batch size 32
  learning_starts: 20000                  # not in Table 8: Tables 6-7 "Learning starts" (see header)

DiscreteWalker2d-v4:
  <<: *mujoco

DiscreteHalfCheetah-v4:
  <<: *mujoco

DiscreteAnt-v4:
  <<: *mujoco

DiscreteHumanoid-v4:
  <<: *mujoco

# The maintained v5 MuJoCo envs, same configuration (not in the paper).
DiscreteHopper-v5:
  <<: *mujoco

DiscreteWalker2d-v5:
  <<: *mujoco

DiscreteHalfCheetah-v5:
  <<: *mujoco

DiscreteAnt-v5:
  <<: *mujoco

DiscreteHumanoid-v5:
  <<: *mujoco

# === MinAtar (Table 8, column "MinAtar": same values as MuJoCo) ===
MinAtar/Asterix-v1: &minatar
  <<: *mujoco
  buffer_size: 1000000                    # Table 8: Replay capacity 1M (OCR "M")

MinAtar/Breakout-v1:
  <<: *minatar

MinAtar/Freeway-v1:
  <<: *minatar

MinAtar/Seaquest-v1:
  <<: *minatar

MinAtar/SpaceInvaders-v1:
  <<: *minatar
