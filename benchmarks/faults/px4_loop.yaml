# PX4's velocity loop, flown with the station modelling it as a first-order lag (the
# built-in px4_loop profiles, controller.vehicle_model: lag) and as PX4's PID with SIH's
# drag (the *_modelled profiles); px4_sitl adds the position-estimate error PX4 SIH SITL
# showed (0.3 m RMS, reported), i.e. what a SITL flight is.
#   swarm bench faults --seeds 4 --mission paper_20 narrow_passage random_obstacles \
#       --profile-file benchmarks/faults/px4_loop.yaml --out benchmarks/results/px4_loop
# Format: benchmarks/faults/profiles.yaml.
default: [px4_loop, px4_loop_modelled, px4_loop_delay150_loss30,
          px4_loop_delay150_loss30_modelled, px4_sitl, px4_sitl_modelled]
profiles:
  - name: px4_loop_modelled
    description: the px4_loop vehicles, the station modelling PX4's PID and SIH's drag (controller.vehicle_model px4, vehicle_drag 1.0)
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, vehicle: {velocity_loop: px4, drag: 1.0}}
      controller: {vehicle_model: px4, vehicle_drag: 1.0}
  - name: px4_loop_delay150_loss30_modelled
    description: px4_loop_delay150_loss30, the station modelling PX4's PID and SIH's drag
    conditions:
      simulation: {delay: 0.15, packet_loss: 0.3, pos_noise: 0.05, vehicle: {velocity_loop: px4, drag: 1.0}}
      controller: {vehicle_model: px4, vehicle_drag: 1.0}
  - name: px4_sitl
    description: PX4 SIH SITL as flown on 2026-12-16, the velocity PID against drag 1 /s and position estimates 0.3 m (RMS) off, reported; 20 ms one way, σ 5 cm; the station modelling a lag
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, estimate_error: 0.3, estimate_error_tau: 20.0, vehicle: {velocity_loop: px4, drag: 1.0}}
  - name: px4_sitl_modelled
    description: px4_sitl, the station modelling PX4's PID and SIH's drag
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, estimate_error: 0.3, estimate_error_tau: 20.0, vehicle: {velocity_loop: px4, drag: 1.0}}
      controller: {vehicle_model: px4, vehicle_drag: 1.0}
