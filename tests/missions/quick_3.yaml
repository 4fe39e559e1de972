# Test mission: three vehicles in a line abreast fly 4 m north past a pillar and stop.
# Small solver budget and a short path keep the end-to-end tests quick at a raised speed.
name: quick_3
description: three vehicles, one pillar, a short straight leg
vehicles:
  count: 3
  radius: 0.15
  layout: {type: grid, rows: 1, columns: 3, spacing: 1.2, origin: [0.0, 0.0]}
formations:
  - {shape: line, spacing: 1.2, at: start}
leader:
  waypoints: [[0.0, 0.0], [5.0, 0.0]]
  altitude: 1.5
  speed: 0.5
  start_delay: 1.0
obstacles:
  - {type: pillar, center: [2.6, 1.8], radius: 0.25, height: 3.0}
solver:
  name: ivya-nash
  population: 20
  iterations: 30
# game: (the game's weights) and avoidance: (the field's gains) are left at the defaults
# of commander/game.py and commander/avoidance.py.
controller:
  rate: 20.0
safety:
  geofence: {north: [-3.0, 9.0], east: [-4.0, 5.0], alt: [0.0, 3.0]}
simulation:
  seed: 1
  time_limit: 40.0
