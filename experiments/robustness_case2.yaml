# How case 2 degrades when the estimate links between robots are late or lossy. Every directed
# agent -> agent link gets the same constant extra delay (steps of 1 ms on top of the lockstep's
# one step) and the same Bernoulli loss; a receiver holds the newest estimate it may use.
# Sensing and command links stay perfect. `coop sweep experiments/robustness_case2.yaml`
# (6 x 6 x 3 = 108 runs of 20 s simulated). The delays are dense below 10 steps, where a
# reduced grid showed layer 0 breaking, with 50 as the far end.
version: 1
name: robustness_case2
description: case 2 under per-link delay x loss on the estimate links
scenario: case2
topology: ring4
seconds: 20
control: interaction
noise: true
seeds: [0, 1, 2]
# the gains of the measured sweep in README / docs/robustness_case2 (the printed ones)
gains: {k_pi: 150.0, reference_law: paper}
impairments:
  default: {delay_steps: 0, loss: 0.0}
sweep:
  delay_steps: [0, 1, 2, 5, 10, 50]
  loss: [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
