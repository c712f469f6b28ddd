# The paper's learner (its hyperparameter table), unchanged: one sequential simulator, the paper's networks,
# schedules, buffer and learning rates. Values the paper does not give are the defaults (configs/default.yaml)
# and are marked. Expect this to need hours, not minutes: use configs/fast.yaml to train on a laptop.
seed: 0
agent:
  hidden: [256, 512, 512, 128]
  multi_pass: false
train:
  num_envs: 1                 # one simulator, as in the paper
  total_steps: 1000000        # not in the paper
  batch_size: 64
  buffer_size: 100000
  gamma: 0.995
  lr_actor: 0.0001
  lr_q: 0.0001
  target_update: 35000
  epsilon_start: 1.0
  epsilon_end: 0.01
  epsilon_decay: 0.999985
  updates_per_step: 1         # not in the paper
  learning_starts: 1000       # not in the paper
