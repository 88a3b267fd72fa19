# How case 2 degrades when the estimate links between robots are late or lossy (issue 22's map).
# Every directed agent -> agent link gets the same constant extra delay (on top of the
# lockstep's one step of 1 ms) and the same Bernoulli loss; a receiver holds the newest estimate
# it may use. Sensing and command links stay perfect. Every default gain: layer 0 is the linear
# second-order consensus (reference_law: linear); the printed law (15) is one override away:
#     coop sweep experiments/robustness_case2.yaml --jobs 2
#     coop sweep experiments/robustness_case2.yaml --jobs 2 --set gains.reference_law=paper
# (7 x 6 x 3 = 126 runs of 20 s simulated each; README "Robustness", docs/robustness/).
version: 1
name: robustness_case2
description: case 2 under a constant per-link delay x Bernoulli loss on the estimate links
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
  delay_ms: [0, 5, 10, 20, 50, 100, 200]
  loss: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
