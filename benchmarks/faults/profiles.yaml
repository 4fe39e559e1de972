# Fault profiles of `swarm bench faults`: the built-in set (commander/bench/faults.py).
# Copy and edit, then fly it with --profile-file FILE (its profiles are added to the
# built-in ones; one of the same name replaces the built-in profile).
#
# default:    profiles flown without --profiles (optional; default: all of the file's)
# profiles:   a list; each profile has
#   name:         letters, digits and _.+- (unique; 'all' is reserved)
#   description:  one line for the report
#   conditions:   mission sections merged into every mission flown:
#                 simulation, safety, controller, avoidance, game
#                 (nested mappings merge key by key; lists such as dropouts replace)
#
# Times are mission times [s], delay is one way [s], packet_loss a probability,
# pos_noise / vel_noise the standard deviation per axis [m, m/s].
default: [defaults, loss20, delay100, noise10, loss20_delay100_noise10, delay150_loss30]
profiles:
  - name: defaults
    description: 'the common bench conditions: 20 ms one way, no loss, σ 5 cm'
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05}
  - name: loss20
    description: 20 % of the setpoints lost, 20 ms one way, σ 5 cm
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.2, pos_noise: 0.05}
  - name: delay100
    description: 100 ms one way, no loss, σ 5 cm
    conditions:
      simulation: {delay: 0.1, packet_loss: 0.0, pos_noise: 0.05}
  - name: noise10
    description: position noise σ 10 cm, 20 ms one way, no loss
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.1}
  - name: loss20_delay100_noise10
    description: 20 % loss, 100 ms one way, σ 10 cm
    conditions:
      simulation: {delay: 0.1, packet_loss: 0.2, pos_noise: 0.1}
  - name: delay150_loss30
    description: 150 ms one way, 30 % loss, σ 5 cm
    conditions:
      simulation: {delay: 0.15, packet_loss: 0.3, pos_noise: 0.05}
  - name: gusts
    description: wind gusts σ 0.5 m/s, 20 ms one way, σ 5 cm
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, wind: {gust_sigma: 0.5}}
  - name: downwash
    description: the downwash model of Table 3 (radius 0.3 m, depth 1.5 m, 2 m/s² at the rotor), 20 ms one way, σ 5 cm
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, downwash: {radius: 0.3, depth: 1.5, accel: 2.0}}
  - name: dropouts
    description: vehicle 1 leaves the formation at 10 s and vehicle 3 at 20 s (each lands in place), 20 ms one way, σ 5 cm
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, dropouts: [{vehicle: 1, time: 10.0}, {vehicle: 3, time: 20.0}]}
  - name: false_landing
    description: the land detector of vehicle 2 reports landed in the air at 12 s; PX4 disarms 2 s later and it falls
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, false_landings: [{vehicle: 2, time: 12.0}]}
  - name: link_cut
    description: the link of vehicle 2 is down both ways from 12 s to 22 s (offboard loss, hold, then land)
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, link_cuts: [{vehicle: 2, start: 12.0, end: 22.0}]}
  - name: station_lag
    description: 'a busy ground station: each tick''s setpoints leave 50-200 ms after its samples were read, 20 ms one way, σ 5 cm'
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, station_lag: [0.05, 0.2]}
  - name: estimate_error
    description: 'PX4 SITL''s EKF2: position estimates 0.3 m (RMS) off the truth, wandering over 20 s, and reported; 20 ms one way, σ 5 cm'
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, estimate_error: 0.3, estimate_error_tau: 20.0}
  - name: px4_loop
    description: the vehicles fly PX4's velocity PID against SIH's drag (1 /s, not cancelled) instead of the idealised lag; 20 ms one way, σ 5 cm
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, vehicle: {velocity_loop: px4, drag: 1.0}}
  - name: px4_loop_delay150_loss30
    description: 'the px4_loop vehicles on the worst link: 150 ms one way, 30 % loss, σ 5 cm'
    conditions:
      simulation: {delay: 0.15, packet_loss: 0.3, pos_noise: 0.05, vehicle: {velocity_loop: px4, drag: 1.0}}
