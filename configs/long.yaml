# fast.yaml with a 3.3x longer budget (issue 15's lever "a longer training budget"): 150,000 steps, with the
# exploration stretched to match (epsilon reaches its floor near the end, as fast.yaml's does near 45,000).
# The scenario is the paper's (configs/default.yaml); everything else is fast.yaml's. Bounded at 30 minutes on
# 2 CPU cores: `zmerge train --config configs/long.yaml --max-minutes 30` (docs/results.md, A longer budget).
seed: 0
reward:
  collision_penalty: 30.0
  comfort_jerk: 2.0         # |jerk| above 2 m/s^3 priced in the comfort term (docs/results.md, Ablation: comfort)
agent:
  hidden: [128, 128]
  multi_pass: false
  shield: true
  mask_infeasible: true     # lane changes the profiler would refuse are never chosen (docs/results.md, Ablation)
  accel_max: 2.0            # accelerate's upper bound, below metrics.acceptable_accel (docs/results.md, Ablation: comfort)
train:
  num_envs: 32
  max_agent_share: 0.12
  total_steps: 150000
  chunk_steps: 500
  batch_size: 256
  buffer_size: 400000
  learning_starts: 5000
  updates_per_step: 1
  gamma: 0.99
  lr_actor: 0.0003
  lr_q: 0.0005
  grad_clip: 10.0
  target_update: 1000
  epsilon_start: 1.0
  epsilon_end: 0.05
  epsilon_decay: 0.99998     # 0.99998^150000 = 0.05, fast.yaml: 0.99993^45000 = 0.04
  param_noise: 0.1
  eval_every: 10000
  eval_envs: 16
  eval_steps: 1000
  checkpoint_every: 10000
