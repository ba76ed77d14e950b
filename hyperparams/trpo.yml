# TRPO (sb3-contrib) on the paper's 14-environment suite (RL-Zoo format).
# Source: paper App. H, Table 7 ("TRPO hyperparameters, based on Schulman et al. 2015");
# columns Classic | MuJoCo | MinAtar. The paper used the SB3 family's TRPO (paper Sec. 6, footnote 2).
# Each family's first entry holds the full configuration (a YAML anchor); the others merge it.
#
# Mapping of Table 7 rows to sb3-contrib TRPO arguments:
#   Horizon -> n_steps; GAE parameter -> gae_lambda; Stepsize 0.01 -> target_kl (the KL trust-region
#   size of TRPO's step); Learning rate -> learning_rate (in sb3-contrib, the critic's Adam step size;
#   the policy step is set by target_kl); Batch size -> batch_size (critic minibatch);
#   Architecture / Activation -> policy_kwargs (net_arch, activation_fn).
# Rows without a TRPO meaning, dropped: "Learning starts" (5000 | 20000 | 20000) and
#   "Replay capacity" (OCR "M M M", i.e. 1M): TRPO is on-policy, no warm-up and no replay buffer.
# Not in Table 7: n_envs (RL-Zoo default 1), n_critic_updates, cg_* and line-search settings (defaults).
# n_timesteps: 5e6 (paper Sec. 6 / App. E). Every entry applies the paper's 5000-step episode cap
# (App. H), an outer cap that never lengthens an episode.

# === Classic control (Table 7, column "Classic") ===
CartPole-v1: &classic
  n_timesteps: !!float 5e6
  policy: 'MlpPolicy'
  env_wrapper:
    - staq_sb3.envs.PaperTimeLimit:
        max_episode_steps: 5000           # App. H: time limit of 5000 steps in all environments
  gamma: 0.99                             # Table 7: Discount factor 0.99
  n_steps: 2048                           # Table 7: Horizon 2048
  gae_lambda: 0.95                        # Table 7: GAE parameter 0.95
  target_kl: 0.01                         # Table 7: Stepsize 0.01
  policy_kwargs: "dict(net_arch=[64, 64], activation_fn=nn.Tanh)"  # Table 7: 64 x 2, Tanh
  learning_rate: !!float 3e-4             # Table 7: Learning rate 3x10^-4
  batch_size: 64                          # Table 7: Batch size 64

Acrobot-v1:
  <<: *classic

LunarLander-v3:                           # LunarLander-v2 in the paper (v3 in current Gymnasium)
  <<: *classic

MountainCar-v0:
  <<: *classic

# === MuJoCo, discretised to 2d+1 actions (Table 7, column "MuJoCo": same values as Classic) ===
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
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.Tanh)"  # Table 7 footnote: Humanoid-v4 hidden size 256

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

# === MinAtar (Table 7, column "MinAtar") ===
MinAtar/Asterix-v1: &minatar
  <<: *classic
  n_steps: 2048                           # Table 7: Horizon 2048
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.Tanh)"  # Table 7: 256 x 2, Tanh
  learning_rate: !!float 3e-4             # Table 7: Learning rate 3x10^-4 (OCR "3x1074")
  batch_size: 64                          # Table 7: Batch size 64

MinAtar/Breakout-v1:
  <<: *minatar

MinAtar/Freeway-v1:
  <<: *minatar

MinAtar/Seaquest-v1:
  <<: *minatar

MinAtar/SpaceInvaders-v1:
  <<: *minatar
