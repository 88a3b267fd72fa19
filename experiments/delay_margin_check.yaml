# The predicted delay margin of layer 0 against the closed loop (issue 22): case 2 on ring4 with
# k_d = 30 (agents/delay_margin.py predicts stability to 38 steps: a root reaches the unit circle
# at 38.4 steps), a finer delay grid around the prediction, no loss. Beyond the margin layer 0's
# slowest mode grows, so the reference error at the end (its motion is over at 6.5 s) rises from
# its decay to a growing oscillation.
#     coop topology check topologies/ring4.yaml            (the margins of the default gains)
#     coop sweep experiments/delay_margin_check.yaml --jobs 2
#     coop sweep experiments/delay_margin_check.yaml --jobs 2 --set topology=ring8 \
#         --set gains.k_d=100 --set 'sweep.delay_ms=[0,70,80,87,88,95,110]'
#       (the default gains on ring8: margin 87 steps)
version: 1
name: delay_margin_check
description: case 2 across layer 0's predicted delay margin (ring4, k_d = 30, 38 steps)
scenario: case2
topology: ring4
seconds: 20
control: interaction
noise: true
seeds: [0]
gains: {k_d: 30.0}
impairments:
  default: {loss: 0.0}
sweep:
  delay_ms: [0, 30, 36, 38, 39, 40, 42, 46, 50]
