# Narrow passage (the paper's warehouse scenario, Fig. 11): six vehicles in a 2x3 grid
# change into a column before a 1.4 m wide corridor between two shelves, fly through it in
# file and open back into the grid after it.
name: narrow_passage
description: grid -> column through a corridor between shelves -> grid
vehicles:
  count: 6
  radius: 0.15
  layout: {type: grid, rows: 2, columns: 3, spacing: 1.0, origin: [0.0, 0.0]}
formations:
  - {shape: grid, rows: 2, columns: 3, spacing: 1.0, at: start}
  - {shape: column, spacing: 1.0, at: {waypoint: 1}}
  - {shape: grid, rows: 2, columns: 3, spacing: 1.0, at: {waypoint: 2}}
leader:
  waypoints: [[0.0, 0.0], [1.0, 0.0], [12.5, 0.0], [16.0, 0.0]]
  altitude: 1.5
  speed: 0.3
  start_delay: 1.0
obstacles:
  # Shelves 3 m long, 2 m deep, 2.5 m high; the corridor between them spans east -0.7..0.7.
  - {type: shelf, center: [7.5, -1.7], size: [3.0, 2.0, 2.5], name: west shelf}
  - {type: shelf, center: [7.5, 1.7], size: [3.0, 2.0, 2.5], name: east shelf}
solver:
  name: ivya-nash
  population: 20
  iterations: 100
# game: (the game's weights) and avoidance: (the field's gains) are left at the defaults
# of commander/game.py and commander/avoidance.py.
controller:
  rate: 20.0
safety:
  geofence: {north: [-4.0, 20.0], east: [-4.0, 4.0], alt: [0.0, 3.0]}
simulation:
  seed: 0
  time_limit: 120.0
