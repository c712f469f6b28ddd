# zmerge default scenario: the Z-Merge paper's 320 m merge segment (docs/scenario.md; departures from the paper: docs/paper_departures.md).
# Override any key from the command line: --set traffic.penetration_rate=0.4
seed: 0
road:                       # metres along the mainline axis x; m/s
  length: 320.0             # exit
  warmup_end: 50.0          # warm-up 0-50, pre-merging zone 50-200
  merge_start: 200.0        # merging point (MP); merging zone 200-300
  accel_lane_end: 300.0     # dead end of lane 0 (acceleration lane)
  ramp_length: 100.0        # on-ramp 100-200 (lane 0)
  mainline_lanes: 2         # lanes 1 (right) and 2 (left)
  speed_limit: 32.0
traffic:
  mainline_flow: 3600.0     # veh/h per mainline lane, Poisson
  ramp_flow: 900.0          # veh/h on the ramp, Poisson
  penetration_rate: 0.6     # share of AVs among arrivals
  max_vehicles: 128         # vehicle slots per environment
  depart_speed: max         # insertion: max (highest safe speed) | desired (only at the desired speed, once safe)
driver:                     # SUMO defaults for IDM; LC2013-like lane changing
  model: idm                # car following of human drivers: idm | krauss (SUMO's default, dawdling sigma)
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
  lc_cooperative_margin: 0.0     # m, extra room of a follower braking for a merger (0 = SUMO)
  lc_cooperative_speed: -1.0     # LC2013 lcCooperativeSpeed (-1 = lc_cooperative, SUMO's default)
  lc_strategic: 1.0              # LC2013 lcStrategic
  lc_lookahead_left: 2.0         # LC2013 lcLookaheadLeft
  speed_gain_threshold: 0.2
  keep_right_time: 5.0
  keep_right_acceptance_time: 7.0
  overtake_right: false
  congested_speed: 16.6667
  no_pass_right: lc2013      # no overtaking on the right: lc2013 (SUMO's form, docs/model.md) | follow (a safe gap, the model before 2026-12-20)
  sigma: 0.5                # Krauss dawdling (driver.model=krauss only; SUMO's default)
sim:
  step_length: 0.1
  collision_min_gap_factor: 0.0   # physical overlap (SUMO --collision.mingap-factor 0)
  view_slots: 48            # batches step their emptier roads on 48-slot views (same results; 0 = off)
  small_view_slots: 32      # ... or on 32-slot views in a step where enough roads fit them (0 = off)
  view_min_envs: 64         # ... from this many environments
  view_large_share: 0.125   # share of a batch stepped on all slots (the fullest roads)
  block_envs: 256           # chunked rollouts step larger batches block by block (cache; 0 = all at once)
metrics:
  queue_speed: 2.0          # queue = consecutive vehicles below this speed
  stop_speed: 0.1           # a ramp vehicle below this on the acceleration lane has stopped
  comfort_accel: 1.47
  acceptable_accel: 2.12
v2x:
  v2v_range: 100.0
  v2x_range: 500.0
  rsu_period_steps: 1
  latency_steps: 0
  packet_loss: 0.0
env:
  method: zmerge            # zmerge | baseline1 | baseline2 | baseline3 | hv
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
  comfort_jerk: 0.0          # |jerk| above this is penalised in the comfort term, m/s^3 (0 = off: the paper's term)
  speed_min: 0.0
  lateral_min: 0.5
  collision_penalty: 0.0     # extra, unsquashed penalty in a collision step (0 = the paper's reward)
agent:
  hidden: [256, 512, 512, 128]
  accel_min: -4.5
  accel_max: 2.6
  gap_min: 5.0
  gap_max: 20.0
  multi_pass: false
  shield: false              # safety shield on lane changes and accelerations (actions.py); off = the paper's profiler
  cap_idm_accel: false       # AVs' own IDM accel = min(driver.accel, accel_max) (types.av_accel; docs/model.md)
  mask_infeasible: false     # greedy/exploring choice and target skip what the profiler would refuse (actions.feasible_kinds)
train:
  num_envs: 1   # parallel training environments
  total_steps: 1000000   # vectorised environment steps of the whole run
  chunk_steps: 100   # steps per compiled chunk (progress, logs, checkpoints)
  batch_size: 64   # transitions per gradient step
  buffer_size: 100000   # replay buffer capacity, transitions
  max_agent_share: 0.3   # the networks act for at most this share of all slots per step (packed); agents beyond it keep
  learning_starts: 1000   # transitions in the buffer before the first gradient step
  updates_per_step: 1   # gradient steps after each environment step
  gamma: 0.995
  lr_actor: 0.0001   # Adam learning rate of the parameter actor
  lr_q: 0.0001   # Adam learning rate of the Q-network
  grad_clip: 10   # global gradient-norm clip of both nets
  huber_delta: 1   # Huber loss threshold
  target_update: 35000   # gradient steps between hard target updates
  epsilon_start: 1
  epsilon_end: 0.01
  epsilon_decay: 0.999985   # epsilon = max(end, start * decay^step)
  param_noise: 0.1   # std of Gaussian noise on the actor's parameters (in [-1, 1] units)
  eval_every: 10000   # steps between greedy evaluations
  eval_envs: 16   # environments per evaluation
  eval_steps: 1000   # steps per evaluation (from an empty road)
  eval_seed: 1000003   # PRNG seed of the evaluation roads, never used in training
  eval_penetration_rate: 0.6   # penetration rate of the evaluation roads
  checkpoint_every: 10000   # steps between checkpoints
randomize:
  enabled: false   # draw the parameters below per training environment and episode
  driver_params: [accel, decel, tau, min_gap, lc_assertive, speed_factor]   # driver.* parameters to randomise
  driver_spread: 0.1   # relative half-width of the driver draws
  demand_spread: 0.0   # relative half-width of the mainline and ramp flow draws
  penetration_rates: []   # [lo, hi]: draw the penetration rate from U(lo, hi) (empty: traffic's)
surrogate:                  # the fast simulator's corrections to driver.* (SUMO always takes driver.*)
  params: []                # driver.* parameters the fast simulator scales (empty: none)
  scales: []                # one factor > 0 per entry of params
calibrate:                  # zmerge calibrate: fit surrogate to SUMO (docs/sim2sim.md)
  params: [lc_assertive, lc_cooperative, lc_speed_gain]   # those that act on this road (docs/sim2sim.md 4)
  scale_min: 0.1            # smallest scale searched
  scale_max: 10.0           # largest scale searched
  fit_demands: [0.3, 1.0]   # demand factors (x traffic flows) used for fitting
  validate_demands: [0.5, 1.25]   # demand factors only used to check the fit
  fit_seeds: [1, 2, 3, 4, 5]    # SUMO seeds used for fitting
  validate_seeds: [11, 12, 13, 14, 15]     # SUMO seeds only used to check the fit
  penetration_rate: 0.0     # AV share of the calibration traffic (AVs drive as HVs)
  duration: 300.0           # simulated seconds per run, from an empty road
  envs: 24                  # fast-simulator roads per demand level and candidate
  population: 32            # candidates per search round
  elites: 6                 # best candidates kept per round
  iterations: 5             # search rounds
  init_spread: 0.5          # std of the first round's log-scales
  metrics: [average_speed_mps, outflow_veh_per_h, queue_accel_lane_mean, queue_premerge_mean, queue_ramp_mean,
            ramp_success_rate_pct, merge_x_mean_m, lane_changes_per_veh]
  tolerances: [0.5, 150.0, 0.5, 0.5, 0.5, 10.0, 5.0, 0.05]   # a gap of this size costs 1
  seed: 0                   # PRNG seed of the search and of the fast simulator's roads
