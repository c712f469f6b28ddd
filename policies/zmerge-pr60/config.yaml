seed: 0
road:
  length: 320.0
  warmup_end: 50.0
  merge_start: 200.0
  accel_lane_end: 300.0
  ramp_length: 100.0
  mainline_lanes: 2
  speed_limit: 32.0
traffic:
  mainline_flow: 3600.0
  ramp_flow: 900.0
  penetration_rate: 0.6
  max_vehicles: 128
  depart_speed: max
driver:
  model: idm
  accel: 2.6
  decel: 4.5
  emergency_decel: 9.0
  tau: 1.0
  min_gap: 2.5
  delta: 4.0
  length: 5.0
  max_speed: 55.56
  speed_factor: 1.0
  lc_assertive: 1.0
  lc_speed_gain: 1.0
  lc_keep_right: 1.0
  lc_cooperative: 1.0
  lc_cooperative_margin: 0.0
  lc_cooperative_speed: -1.0
  lc_strategic: 1.0
  lc_lookahead_left: 2.0
  speed_gain_threshold: 0.2
  speed_gain_lookahead: 1.0
  keep_right_time: 5.0
  keep_right_acceptance_time: 7.0
  overtake_right: false
  congested_speed: 16.6667
  sigma: 0.5
sim:
  step_length: 0.1
  collision_min_gap_factor: 0.0
  view_slots: 48
  small_view_slots: 32
  view_min_envs: 64
  view_large_share: 0.125
  block_envs: 256
metrics:
  queue_speed: 2.0
  stop_speed: 0.1
  comfort_accel: 1.47
  acceptable_accel: 2.12
v2x:
  v2v_range: 100.0
  v2x_range: 500.0
  rsu_period_steps: 1
  latency_steps: 0
  packet_loss: 0.0
env:
  method: zmerge
  episode_steps: 3000
  time_scale: 10.0
  min_speed_for_time: 1.0
reward:
  w_efficiency: 1.0
  w_safety: 1.0
  w_comfort: 0.2
  w_queue: 0.5
  w_deadlock: 0.5
  w_lane_change: 0.1
  ttc_threshold: 1.2
  lateral_threshold: 12.0
  comfort_accel: 2.6
  comfort_jerk: 2.0
  speed_min: 0.0
  lateral_min: 0.5
  collision_penalty: 30.0
agent:
  hidden:
  - 128
  - 128
  accel_min: -4.5
  accel_max: 2.0
  gap_min: 5.0
  gap_max: 20.0
  multi_pass: false
  shield: true
  cap_idm_accel: false
  mask_infeasible: true
train:
  num_envs: 32
  total_steps: 45000
  chunk_steps: 500
  batch_size: 256
  buffer_size: 400000
  max_agent_share: 0.12
  learning_starts: 5000
  updates_per_step: 1
  gamma: 0.99
  lr_actor: 0.0003
  lr_q: 0.0005
  grad_clip: 10.0
  huber_delta: 1.0
  target_update: 1000
  epsilon_start: 1.0
  epsilon_end: 0.05
  epsilon_decay: 0.99993
  param_noise: 0.1
  eval_every: 10000
  eval_envs: 16
  eval_steps: 1000
  eval_seed: 1000003
  eval_penetration_rate: 0.6
  checkpoint_every: 10000
randomize:
  enabled: false
  driver_params:
  - accel
  - decel
  - tau
  - min_gap
  - lc_assertive
  - speed_factor
  driver_spread: 0.1
  demand_spread: 0.0
  penetration_rates: []
surrogate:
  params: []
  scales: []
calibrate:
  params:
  - lc_assertive
  - lc_cooperative
  - lc_cooperative_margin
  - lc_speed_gain
  - lc_keep_right
  scale_min: 0.1
  scale_max: 10.0
  fit_demands:
  - 0.3
  - 1.0
  validate_demands:
  - 0.5
  - 1.25
  fit_seeds:
  - 1
  - 2
  - 3
  - 4
  - 5
  validate_seeds:
  - 11
  - 12
  - 13
  - 14
  - 15
  penetration_rate: 0.0
  duration: 300.0
  envs: 24
  population: 32
  elites: 6
  iterations: 5
  init_spread: 0.5
  metrics:
  - average_speed_mps
  - outflow_veh_per_h
  - queue_accel_lane_mean
  - queue_premerge_mean
  - queue_ramp_mean
  - ramp_success_rate_pct
  - merge_x_mean_m
  - lane_changes_per_veh
  tolerances:
  - 0.5
  - 150.0
  - 0.5
  - 0.5
  - 0.5
  - 10.0
  - 5.0
  - 0.05
  seed: 0
