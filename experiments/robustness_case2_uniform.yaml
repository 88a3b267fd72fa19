# The map's random-delay row: every estimate link's extra delay drawn per message, uniform on
# whole milliseconds 0..high (a message overtaken by a newer one is never used), x loss.
#     coop sweep experiments/robustness_case2_uniform.yaml --jobs 2
#     coop sweep experiments/robustness_case2_uniform.yaml --jobs 2 --set gains.reference_law=paper
# (2 x 3 x 3 = 18 runs of 20 s simulated each; README "Robustness", docs/robustness/).
version: 1
name: robustness_case2_uniform
description: case 2 under a uniform random per-message delay x Bernoulli loss on the estimate links
scenario: case2
topology: ring4
seconds: 20
control: interaction
noise: true
seeds: [0, 1, 2]
gains: {}
impairments:
  default: {loss: 0.0}
sweep:
  delay_ms: [{dist: uniform, low: 0, high: 50}, {dist: uniform, low: 0, high: 200}]
  loss: [0.0, 0.2, 0.5]
