# A tiny training run for the tests: small networks, few environments, a few thousand steps.
seed: 0
traffic:
  max_vehicles: 32
env:
  method: zmerge
  episode_steps: 400
agent:
  hidden: [64, 64]
  mask_infeasible: true     # as configs/fast.yaml: lane changes the profiler would refuse are never chosen
train:
  num_envs: 8
  total_steps: 1500
  chunk_steps: 100
  batch_size: 128
  buffer_size: 20000
  learning_starts: 500
  updates_per_step: 1
  gamma: 0.95
  lr_actor: 0.001
  lr_q: 0.001
  target_update: 200
  epsilon_start: 1.0
  epsilon_end: 0.05
  epsilon_decay: 0.998
  eval_every: 500
  eval_envs: 4
  eval_steps: 300
  checkpoint_every: 500
