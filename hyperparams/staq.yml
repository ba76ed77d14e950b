# StaQ on the paper's 14-environment suite (RL-Zoo format).
# Source: paper App. H, Table 5 ("StaQ hyperparameters"); SPEC.md Sec. 8.
# Columns of Table 5: Classic | MuJoCo | MinAtar. Each family's first entry holds the full
# configuration (a YAML anchor); the other entries merge it (`<<:`) and override what differs.
#
# Keys that Table 5 does not list:
#   train_freq: 1, gradient_steps: 1  -- one gradient step per environment step (paper Sec. 5,
#       "256 x 5000 samples per iteration"; SPEC Sec. 6).
#   weight_correction: true            -- the weight-corrected update of paper Eq. 13-14 (SPEC Sec. 2).
#   target_estimate: sample            -- one sampled next action a' ~ pi_k (paper Sec. 6, "similar to SAC").
#   behavior: epsilon_softmax          -- paper Sec. 6 ("e-softmax policy"); MountainCar: see its entry.
#   learning_starts                    -- not given by the paper: left to the StaQ class default.
#   n_timesteps: 5e6                   -- paper Sec. 6 / App. E (5 million steps).
# "Architecture 256 x 2, Activation ReLu" -> policy_kwargs net_arch=[256, 256], activation_fn=nn.ReLU.
# Every entry applies the paper's 5000-step episode cap (App. H), an outer cap that never lengthens an
# episode (CartPole stays at 500, MuJoCo at 1000; MinAtar ids already carry it in their registration).

# === Classic control (Table 5, column "Classic") ===
CartPole-v1: &classic
  n_timesteps: !!float 5e6
  policy: 'MlpPolicy'
  env_wrapper:
    - staq_sb3.envs.PaperTimeLimit:
        max_episode_steps: 5000           # App. H: time limit of 5000 steps in all environments
  gamma: 0.99                             # Table 5: Discount 0.99
  memory_size: 300                        # Table 5: Memory size (M) 300
  policy_update_interval: 5000            # Table 5: Policy update interval 5000
  target_agg: 'mean'                      # Table 5: Ensembling mode mean
  target_update_interval: 200             # Table 5: Target type hard, Target update interval 200
  epsilon: 0.05                           # Table 5: Epsilon 0.05 (epsilon-softmax)
  reward_scale: 10.0                      # Table 5: Reward scale 10
  kl_weight: 20.0                         # Table 5: KL weight (eta) 20
  ent_weight_initial: 2.0                 # Table 5: Initial scaled ent. weight 2.0
  ent_weight_final: 0.4                   # Table 5: Final scaled ent. weight 0.4
  ent_decay_steps: 500000                 # Table 5: Decay steps 500K
  policy_kwargs: "dict(net_arch=[256, 256], activation_fn=nn.ReLU)"  # Table 5: 256 x 2, ReLU
  learning_rate: !!float 1e-4             # Table 5: Learning rate 0.0001
  buffer_size: 50000                      # Table 5: Replay capacity 50K
  batch_size: 256                         # Table 5: Batch size 256
  train_freq: 1                           # not in Table 5: one gradient step per env step (SPEC Sec. 6)
  gradient_steps: 1                       # not in Table 5: idem
  behavior: 'epsilon_softmax'             # paper Sec. 6
  weight_correction: true                 # paper Eq. 13-14
  target_estimate: 'sample'               # paper Sec. 6: one sampled a'

Acrobot-v1:
  <<: *classic

LunarLander-v3:                           # LunarLander-v2 in the paper (v3 in current Gymnasium)
  <<: *classic

MountainCar-v0:
  <<: *classic
  # SPEC Sec. 4 / paper App. D.5: epsilon-greedy on top of xi instead of epsilon-softmax. App. D.5's
  # MountainCar tweaks also shorten the policy update interval (5000 -> 500) and scale the initial
  # network weights x20; those are NOT applied here (Table 5 values kept; the x20 init has no
  # constructor argument). Table 2's StaQ score on MountainCar (-200) is the main configuration's.
  behavior: 'epsilon_greedy'

# === MuJoCo, discretised to 2d+1 actions (Table 5, column "MuJoCo") ===
DiscreteHopper-v4: &mujoco
  <<: *classic
  target_agg: 'min'                       # Table 5: Ensembling mode min
  reward_scale: 1.0                       # Table 5 footnote: "Hopper-v4 uses a reward scale of 1"
  kl_weight: 10.0                         # Table 5: KL weight (eta) 10
  ent_decay_steps: 1000000                # Table 5: Decay steps 1M

DiscreteWalker2d-v4: &mujoco-scaled
  <<: *mujoco
  reward_scale: 10.0                      # Table 5: Reward scale 10 (MuJoCo, except Hopper)

DiscreteHalfCheetah-v4:
  <<: *mujoco-scaled

DiscreteAnt-v4:
  <<: *mujoco-scaled

DiscreteHumanoid-v4:
  <<: *mujoco-scaled

# The maintained v5 MuJoCo envs, same configuration (not in the paper).
DiscreteHopper-v5:
  <<: *mujoco

DiscreteWalker2d-v5:
  <<: *mujoco-scaled

DiscreteHalfCheetah-v5:
  <<: *mujoco-scaled

DiscreteAnt-v5:
  <<: *mujoco-scaled

DiscreteHumanoid-v5:
  <<: *mujoco-scaled

# === MinAtar (Table 5, column "MinAtar") ===
MinAtar/Asterix-v1: &minatar
  <<: *classic
  target_agg: 'mean'                      # Table 5: Ensembling mode mean
  reward_scale: 200.0                     # Table 5: Reward scale 200
  kl_weight: 20.0                         # Table 5: KL weight (eta) 20
  ent_decay_steps: 1000000                # Table 5: Decay steps "M" in the OCR, read as 1M (SPEC Sec. 8)

MinAtar/Breakout-v1:
  <<: *minatar

MinAtar/Freeway-v1:
  <<: *minatar

MinAtar/Seaquest-v1:
  <<: *minatar

MinAtar/SpaceInvaders-v1:
  <<: *minatar

# === Atari (not in the paper: it has no Atari column) ===
# RL-Zoo uses this entry for any Atari id (e.g. BreakoutNoFrameskip-v4, ALE/Breakout-v5), as its own
# `atari` entries: needs ale-py (pip install -e ".[atari]"). Where each value comes from:
#   zoo  = rl_zoo3/hyperparams/dqn.yml, key `atari` (SB3 DQN's tuned Atari setting);
#   T5   = paper Table 5, column MinAtar (the paper's closest domain: images, rewards in {0, 1} like
#          AtariWrapper's clipped rewards).
# Memory: a 100K replay of 4x84x84 uint8 frames is ~5.6 GB (obs + next obs, as the zoo's DQN), and the
# M=300 stack of NatureCNN critics ~2 GB in float32 (README, "Networks"); a smaller memory_size halves it.
atari:
  env_wrapper:
    - stable_baselines3.common.atari_wrappers.AtariWrapper   # zoo
  frame_stack: 4                          # zoo
  policy: 'CnnPolicy'                     # zoo (NatureCNN; net_arch [] after it, as SB3's DQN)
  n_timesteps: !!float 1e7                # zoo
  buffer_size: 100000                     # zoo
  learning_rate: !!float 1e-4             # zoo (= Table 5's 0.0001)
  batch_size: 32                          # zoo
  learning_starts: 100000                 # zoo
  target_update_interval: 1000            # zoo (gradient steps between hard target updates)
  train_freq: 4                           # zoo
  gradient_steps: 1                       # zoo
  optimize_memory_usage: false            # zoo
  gamma: 0.99                             # zoo / T5
  memory_size: 300                        # T5: Memory size (M) 300
  policy_update_interval: 5000            # T5: Policy update interval 5000 (environment steps)
  target_agg: 'mean'                      # T5: Ensembling mode mean
  epsilon: 0.05                           # T5: Epsilon 0.05 (epsilon-softmax)
  reward_scale: 200.0                     # T5: Reward scale 200 (MinAtar)
  kl_weight: 20.0                         # T5: KL weight (eta) 20
  ent_weight_initial: 2.0                 # T5: Initial scaled ent. weight 2.0
  ent_weight_final: 0.4                   # T5: Final scaled ent. weight 0.4
  ent_decay_steps: 1000000                # T5: Decay steps 1M
  behavior: 'epsilon_softmax'             # paper Sec. 6
  weight_correction: true                 # paper Eq. 13-14
  target_estimate: 'sample'               # paper Sec. 6: one sampled a'
