# Formation changes without obstacles: eight vehicles go grid -> triangle (at a time) ->
# circle (at a waypoint) -> V (at the next waypoint); each change reassigns vehicles to
# slots by minimum total distance.
name: formation_change
description: grid, triangle, circle and V in sequence around a square path
vehicles:
  count: 8
  radius: 0.15
  layout: {type: grid, rows: 2, columns: 4, spacing: 1.2, origin: [0.0, 0.0]}
formations:
  - {shape: grid, rows: 2, columns: 4, spacing: 1.2, at: start}
  - {shape: triangle, spacing: 1.2, at: {time: 8.0}}
  - {shape: circle, spacing: 1.2, at: {waypoint: 1}}
  - {shape: v, spacing: 1.0, angle: 40.0, at: {waypoint: 2}}
leader:
  waypoints: [[0.0, 0.0], [6.0, 0.0], [6.0, 6.0], [0.0, 6.0]]
  altitude: 2.0
  speed: 0.5
  start_delay: 1.0
solver:
  name: ivya-nash
  population: 20
  iterations: 100
# game: (the game's weights) and avoidance: (the field's gains) are left at the defaults
# of commander/game.py and commander/avoidance.py.
controller:
  rate: 20.0
safety:
  geofence: {north: [-5.0, 11.0], east: [-5.0, 11.0], alt: [0.0, 4.0]}
simulation:
  seed: 0
  time_limit: 90.0
