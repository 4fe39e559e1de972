# Replay regression flight: three vehicles in a line abreast fly 2 m north past a pillar.
# Recorded with `swarm run` on the bundled emulator into tests/data/replay_flight/ (see
# tests/test_replay.py for the command); the test replays it through today's control law.
name: replay_3
description: three vehicles, one pillar, a 2 m leg (replay regression record)
vehicles:
  count: 3
  radius: 0.15
  layout: {type: grid, rows: 1, columns: 3, spacing: 1.2, origin: [0.0, 0.0]}
formations:
  - {shape: line, spacing: 1.2, at: start}
leader:
  waypoints: [[0.0, 0.0], [2.0, 0.0]]
  altitude: 1.5
  speed: 0.5
  start_delay: 0.5
obstacles:
  - {type: pillar, center: [1.5, 1.9], radius: 0.25, height: 3.0}
solver:
  name: ivya-nash
  population: 20
  iterations: 30
controller:
  rate: 20.0
safety:
  geofence: {north: [-3.0, 6.0], east: [-4.0, 5.0], alt: [0.0, 3.0]}
simulation:
  seed: 7
  time_limit: 6.0
