# The control law before latency-aware prediction and the CBF safety filter, on two of
# the built-in link profiles, for a before/after comparison on the same seeds:
#   swarm bench faults --profile-file benchmarks/faults/earlier_law.yaml \
#       --profiles delay100 delay100_earlier loss20_delay100_noise10 \
#                  loss20_delay100_noise10_earlier --mission random_obstacles --seeds 2
default: [delay100_earlier, loss20_delay100_noise10_earlier]
profiles:
  - name: delay100_earlier
    description: 100 ms one way, no loss, σ 5 cm; newest sample taken as the present, projection filter
    conditions:
      simulation: {delay: 0.1, packet_loss: 0.0, pos_noise: 0.05}
      controller: {latency_compensation: false, safety_filter: projection}
  - name: loss20_delay100_noise10_earlier
    description: 20 % loss, 100 ms one way, σ 10 cm; newest sample taken as the present, projection filter
    conditions:
      simulation: {delay: 0.1, packet_loss: 0.2, pos_noise: 0.1}
      controller: {latency_compensation: false, safety_filter: projection}
