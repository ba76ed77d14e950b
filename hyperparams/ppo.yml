# PPO (stable-baselines3) on the paper's 14-environment suite (RL-Zoo format).
# Source: paper App. H, Table 6 ("PPO hyperparameters, based on Schulman et al. 2017");
# columns Classic | MuJoCo | MinAtar. The paper used SB3's PPO (paper Sec. 6, footnote 2).
# Each family's first entry holds the full configuration (a YAML anchor); the others merge it.
#
# Mapping of Table 6 rows to SB3 PPO arguments:
#   Horizon -> n_steps; Num. epochs -> n_epochs; GAE parameter -> gae_lambda; VF coefficient -> vf_coef;
#   Entropy coefficient -> ent_coef; Clipping parameter -> clip_range; Batch size -> batch_size;
#   Architecture / Activation -> policy_kwargs (net_arch, activation_fn).
# Rows without a PPO meaning, dropped: "Learning starts" (5000 | 20000 | 20000) and
#   "Replay capacity" (1M | 1M | 50K): PPO is on-policy, it has neither a warm-up nor a replay buffer.
# MinAtar: "alpha is linearly annealed from 1 to 0 over the course of learning" and multiplies the
#   learning rate and the clipping parameter -> RL-Zoo's `lin_` schedules.
# Not in Table 6: n_envs (RL-Zoo default 1), max_grad_norm, normalize_advantage (SB3 defaults).
# n_timesteps: 5e6 (paper Sec. 6 / App. E). Every entry applies the paper's 5000-step episode cap
# (App. H), an outer cap that never lengthens an episode.

# === Classic control (Table 6, column "Classic") ===
CartPole-v1: &classic
  n_timesteps: !!float 5e6
  policy: 'MlpPolicy'
  env_wrapper:
    - staq_sb3.envs.PaperTimeLimit:
        max_episode_steps: 5000           # App. H: time limit of 5000 steps in all environments
  gamma: 0.99                             # Table 6: Discount factor 0.99
  n_steps: 2048                           # Table 6: Horizon 2048
  n_epochs: 10                            # Table 6: Num. epochs 10
  gae_lambda: 0.95                        # Table 6: GAE parameter 0.95
  vf_coef: 0.5                            # Table 6: VF coefficient 0.5
  ent_coef: 0.0                           # Table 6: Entropy coefficient 0
  clip_range: 0.2                         # Table 6: Clipping parameter 0.2
  policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.Tanh)"  # Table 6: 64 x 2, Tanh
  learning_rate: !!float 3e-4             # Table 6: Learning rate 3x10^-4
  batch_size: 64                          # Table 6: Batch size 64

Acrobot-v1:
  <<: *classic

LunarLander-v3:                           # LunarLander-v2 in the paper (v3 in current Gymnasium)
  <<: *classic

MountainCar-v0:
  <<: *classic

# === MuJoCo, discretised to 2d+1 actions (Table 6, column "MuJoCo": same values as Classic) ===
DiscreteHopper-v4: &mujoco
  <<: *classic

DiscreteWalker2d-v4:
  <<: *mujoco

DiscreteHalfCheetah-v4:
  <<: *mujoco

DiscreteAnt-v4:
  <<: *mujoco

DiscreteHumanoid-v4: &humanoid
  <<: *mujoco
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.Tanh)"  # Table 6 footnote: Humanoid-v4 hidden size 256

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
  <<: *humanoid

# === MinAtar (Table 6, column "MinAtar") ===
MinAtar/Asterix-v1: &minatar
  <<: *classic
  n_steps: 1024                           # Table 6: Horizon 1024
  n_epochs: 3                             # Table 6: Num. epochs 3
  vf_coef: 1.0                            # Table 6: VF coefficient 1
  ent_coef: 0.01                          # Table 6: Entropy coefficient 0.01
  clip_range: lin_0.1                     # Table 6: Clipping parameter 0.1 x alpha (alpha: 1 -> 0 linearly)
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.Tanh)"  # Table 6: 256 x 2, Tanh
  learning_rate: lin_2.5e-4               # Table 6: Learning rate 2.5x10^-4 x alpha (OCR "25x10^-4"; see note)
  batch_size: 32                          # Table 6: Batch size 32
  # OCR note: the MinAtar learning rate reads "25x107* x a"; read as 2.5x10^-4 x alpha, the value of
  # Schulman et al. 2017 (Atari), which Table 6 says it is based on.

MinAtar/Breakout-v1:
  <<: *minatar

MinAtar/Freeway-v1:
  <<: *minatar

MinAtar/Seaquest-v1:
  <<: *minatar

MinAtar/SpaceInvaders-v1:
  <<: *minatar
