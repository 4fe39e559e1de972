# Test mission: four vehicles in a column fly 10 m north. When the leading vehicle stops
# (its link dies and it keeps hovering), the three behind it must pass around it.
name: column_4
description: four vehicles in a column, a straight leg north
vehicles:
  count: 4
  radius: 0.15
  layout: {type: grid, rows: 4, columns: 1, spacing: 1.2, origin: [0.0, 0.0]}
formations:
  - {shape: column, spacing: 1.2, at: start}
leader:
  waypoints: [[0.0, 0.0], [10.0, 0.0]]
  altitude: 1.5
  speed: 0.5
  start_delay: 1.0
solver:
  name: ivya-nash
  population: 20
  iterations: 30
# game: (the game's weights) and avoidance: (the field's gains) are left at the defaults
# of commander/game.py and commander/avoidance.py.
controller:
  rate: 20.0
safety:
  geofence: {north: [-6.0, 15.0], east: [-5.0, 5.0], alt: [0.0, 3.0]}
simulation:
  seed: 2
  time_limit: 60.0
