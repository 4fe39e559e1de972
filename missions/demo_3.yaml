# demo_5 with three vehicles, for PX4 SITL on a small machine (three SIH instances and the
# station kept real time on 2 cores, five did not). Same path, pillar and V, 40 s of mission time.
# The bundled emulator flies PX4's velocity PID against SIH's drag, as SIH does. The V's
# neighbours are 1.5 m apart where demo_5's are 1 m: SIH's estimates are ~0.3 m off
# (reported), the margins then keep neighbours ~1.3 m apart, and a 1 m V would never close.
name: demo_3
description: three vehicles in a V around a pillar and a corner
vehicles:
  count: 3
  radius: 0.15
  layout:
    type: explicit
    positions: [[0.0, -1.5], [0.0, 0.0], [0.0, 1.5]]
formations:
  - {shape: v, spacing: 1.5, angle: 50.0, at: start}
leader:
  waypoints: [[0.0, 0.0], [8.0, 0.0], [8.0, 6.0]]
  altitude: 1.5
  speed: 0.4
  heading: path
  start_delay: 4.0      # the line closes into the V before the leader moves
obstacles:
  - {type: pillar, center: [4.5, 0.2], radius: 0.3, height: 3.0}
solver:
  name: ivya-nash
  population: 20
  iterations: 100
# game: (the game's weights) and avoidance: (the field's gains) are left at the defaults
# of commander/game.py and commander/avoidance.py.
controller:
  rate: 20.0
  # vehicle_model: px4 with vehicle_drag: 1.0 models SIH's loop; on SITL it flew no
  # better than the default lag (README, "What PX4 SITL really did"), so the lag stays.
safety:
  geofence: {north: [-3.0, 12.0], east: [-5.0, 10.0], alt: [0.0, 3.0]}
metrics:
  eps_rec: 0.15          # above the noise floor of the slot error, as in paper_20.yaml
simulation:
  pos_noise: 0.05
  vel_noise: 0.05
  delay: 0.02
  seed: 0
  time_limit: 90.0
  vehicle: {velocity_loop: px4, drag: 1.0}   # the bundled emulator flies like PX4 SIH
