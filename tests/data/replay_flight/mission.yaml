name: replay_3
description: three vehicles, one pillar, a 2 m leg (replay regression record)
vehicles:
  count: 3
  radius: 0.15
  layout:
    type: grid
    rows: 1
    columns: 3
    spacing: 1.2
    origin:
    - 0.0
    - 0.0
    heading: 0.0
formations:
- shape: line
  spacing: 1.2
  angle: 45.0
  at: {}
leader:
  waypoints:
  - - 0.0
    - 0.0
  - - 2.0
    - 0.0
  speed: 0.5
  altitude: 1.5
  heading: path
  start_delay: 0.5
obstacles:
- type: pillar
  center:
  - 1.5
  - 1.9
  radius: 0.25
  height: 3.0
  base: 0.0
solver:
  name: ivya-nash
  population: 20
  iterations: 30
  warm_start: false
  uncoupled: closed_form
  options: {}
game:
  eta1: 1.0
  eta2: 32.0
  eta3: 2.0
  eta4: 50.0
  d_sep: 0.6
  d_obs: 0.6
  spread: 0.0
avoidance:
  k_a: 1.0
  k_r: 0.25
  k_v: 1.0
  d_safe: 1.0
  mu: -0.3
  d2: 0.0
  hard_radius: 0.3
  hard_ramp: 0.1
  tie_break: 0.3
  pull_ramp: 0.05
  feedforward: true
controller:
  alpha: 0.7
  smoothing: 0.5
  v_max: 1.0
  horizon: 0.3
  filter_iterations: 5
  safety_filter: cbf
  response_time: 0.25
  barrier_rate: 5.0
  latency_compensation: true
  obstacle_margin: 0.05
  qp_max_iter: 4000
  rate: 20.0
safety:
  min_separation: 0.5
  link_loss: hold
  stale_timeout: 1.0
  min_vehicles: 1
  mode_change: release
  dropped_uncertainty_growth: 0.25
  dropped_uncertainty_max: 0.3
  geofence:
    north:
    - -3.0
    - 6.0
    east:
    - -4.0
    - 5.0
    alt:
    - 0.0
    - 3.0
  low_battery:
    threshold: 0.2
    action: land
  land_timeout: 30.0
  arm_timeout: 60.0
simulation:
  pos_noise: 0.05
  vel_noise: 0.05
  arrival_tolerance: 0.2
  arrival_hold: 1.0
  arrival_share: 0.9
  arrival_tau: 0.5
  delay: 0.02
  packet_loss: 0.0
  downwash:
    radius: 0.0
    depth: 1.5
    accel: 3.0
  wind:
    mean:
    - 0.0
    - 0.0
    - 0.0
    gust_sigma: 0.0
    gust_tau: 2.0
  seed: 7
  speed_factor: 1.0
  physics_rate: 50.0
  time_limit: 6.0
  dropouts: []
  link_cuts: []
  false_landings: []
  station_lag: 0.0
recording:
  output_dir: runs
  tlog: true
  plots: true
  nash_gap_every: 1
metrics:
  eps_rec: 0.1
  rec_hold: 1.0
