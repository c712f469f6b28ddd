# The paper's learner (its hyperparameter table), unchanged: one sequential simulator, the paper's networks,
# schedules, buffer and learning rates. Every value the paper does not give is written out here and marked
# "not in the paper" (it is the default of configs/default.yaml); docs/paper_departures.md lists every place
# where zmerge departs from the paper or fills a gap it leaves. Expect this to need hours, not minutes: use
# configs/fast.yaml to train on a laptop.
seed: 0
agent:
  hidden: [256, 512, 512, 128]
  multi_pass: false           # plain P-DQN, as in the paper (MP-DQN is an option of zmerge)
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
  grad_clip: 10.0             # not in the paper (global gradient-norm clip of both nets)
  huber_delta: 1.0            # not in the paper (it names the Huber loss, not its threshold)
  param_noise: 0.1            # not in the paper (exploration noise on the actor's parameters)
  max_agent_share: 0.3        # not in the paper (zmerge packs the agents of a step for the networks)
