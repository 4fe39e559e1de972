# The position-estimate error of PX4 SITL's EKF2, flown twice: with the margins widened by
# the accuracy each vehicle reports (the default law) and with the report ignored.
#   swarm bench faults --seeds 4 --mission paper_20 narrow_passage random_obstacles \
#       --profile-file benchmarks/faults/estimate_error.yaml --out benchmarks/results/estimate_error
# Format: benchmarks/faults/profiles.yaml. estimate_error is also a built-in profile.
default: [estimate_error, estimate_error_ignored]
profiles:
  - name: estimate_error_ignored
    description: the estimate_error profile with the margins ignoring the reported accuracy (controller.estimator_accuracy false)
    conditions:
      simulation: {delay: 0.02, packet_loss: 0.0, pos_noise: 0.05, estimate_error: 0.3, estimate_error_tau: 20.0}
      controller: {estimator_accuracy: false}
