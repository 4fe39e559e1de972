# Reconstruction of the formation-recovery scenario of Li, Gu, Zhang, Wang, "Research on
# Formation Recovery Strategy for UAV Swarms Based on IVYA-Nash Algorithm" (Electronics
# 2025, 14(18), 3653), DESIGN section 6.
#
# Published (real flight, section 3.2 and Appendix A.2): 20 quadrotors of radius 0.15 m in a
# square formation, rows 1.2 m apart, 1 m between neighbours in a row, speed 0.3 m/s,
# obstacles in the middle of the path; positioning noise sigma 0.05 m (position) and
# 0.05 m/s (velocity); communication delay within 15-20 ms; solver population 20 and
# 100 iterations (Table 1), p_chaos 0.3.
#
# Not published, chosen here (the comparison with Table 2 is one of rankings and
# magnitudes, not of the exact numbers):
# - 4 rows x 5 columns (a 4 m wide, 3.6 m deep grid), flying north at 1.5 m altitude; the
#   vehicles take off in place (initial layout = the formation), so the run measures
#   splitting and recovery, not assembly.
# - 18 m of straight path, so the whole grid has passed the obstacles and recovered before
#   the leader stops (the back row clears the last obstacle's influence ~13 m along).
# - three pillars "in the middle of the path": one on the centre column at 7 m, then two
#   between the outer columns at 10 m, so the grid has to split into three streams and then
#   split again before it closes up.
# - gains: the project defaults (sections game, avoidance, controller; declared in
#   commander/game.py, avoidance.py, controller.py) at a 20 Hz control rate. Two of those
#   defaults were set on this mission and kept for all:
#   the game's obstacle term eta4 = 50 with d_obs = 0.6 m (with eta4 = 5 the centre column,
#   whose slots pass straight through the first pillar, is pressed into it: the slot term
#   of 20 vehicles outweighs the clearance term), and a separation filter that looks 0.3 s
#   ahead (one tick plus PX4's ~0.25 s velocity lag) instead of one tick.
# - recovery tolerance 0.15 m instead of 0.1 m (see metrics below).
# - the delay is modelled as 20 ms one way on telemetry and on setpoints.
# - downwash on (vehicles at one altitude do not feel it; it matters when they stack).
name: paper_20
description: 20-vehicle 4x5 grid splits around three pillars and recovers (paper reconstruction)
vehicles:
  count: 20
  radius: 0.15
  layout:
    type: grid
    rows: 4
    columns: 5
    spacing: 1.0        # between neighbours in a row [m]
    row_spacing: 1.2    # between rows [m]
    origin: [0.0, 0.0]
    heading: 0.0
formations:
  - shape: grid
    rows: 4
    columns: 5
    spacing: 1.0
    row_spacing: 1.2
    at: start
leader:
  waypoints:
    - {north: 0.0, east: 0.0, alt: 1.5}
    - {north: 18.0, east: 0.0, alt: 1.5}
  speed: 0.3
  heading: path
  start_delay: 2.0      # hover 2 s at the start before the leader moves
obstacles:
  - {type: pillar, center: [7.0, 0.0], radius: 0.3, height: 3.0, name: centre pillar}
  - {type: pillar, center: [10.0, -1.5], radius: 0.25, height: 3.0, name: left pillar}
  - {type: pillar, center: [10.0, 1.5], radius: 0.25, height: 3.0, name: right pillar}
solver:
  name: ivya-nash
  population: 20
  iterations: 100
  p_chaos: 0.3
  warm_start: false
# game: (the game's weights) and avoidance: (the field's gains) are left at the defaults
# of commander/game.py and commander/avoidance.py.
controller:
  rate: 20.0
safety:
  geofence: {north: [-4.0, 22.0], east: [-5.0, 5.0], alt: [0.0, 3.5]}
  min_separation: 0.5
  link_loss: hold
  stale_timeout: 1.0
  min_vehicles: 10
simulation:
  pos_noise: 0.05       # [m], App. A.2
  vel_noise: 0.05       # [m/s]
  delay: 0.02           # [s] one way
  packet_loss: 0.0
  downwash: {radius: 0.3, depth: 1.5, accel: 2.0}
  seed: 0
  time_limit: 120.0
  arrival_tolerance: 0.2
  arrival_hold: 1.0
recording:
  output_dir: runs
  telemetry_rate: 10.0
metrics:
  # Recovery tolerance. With sigma = 0.05 m positioning noise the worst of the 20 vehicles
  # sits ~0.11 m (median; 0.13 m at the 90th percentile) from its slot in steady flight,
  # so at the DESIGN default of 0.1 m the recovery clock would measure the noise floor
  # and almost never stop; 0.15 m is the tightest tolerance above it.
  eps_rec: 0.15
  rec_hold: 1.0
