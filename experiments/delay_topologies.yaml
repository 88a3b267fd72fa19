# The default gains on late, lossy estimate links beyond ring4 (issue 22): mixed4 (UR5 and Panda),
# ring8, and case 1 (kinematic) on ring4, each at 20 ms + loss 0.2 against its own no-delay run.
#     coop sweep experiments/delay_topologies.yaml --jobs 2
#     coop sweep experiments/delay_topologies.yaml --jobs 2 --set scenario=case1 \
#         --set control=kinematic \
#         --set 'sweep.topology=[ring4]'
version: 1
name: delay_topologies
description: case 2 on mixed4 and ring8 at 20 ms + loss 0.2 against no delay
scenario: case2
topology: ring4
seconds: 20
control: interaction
noise: true
seeds: [0, 1, 2]
gains: {}
sweep:
  topology: [mixed4, ring8]
  impairments.default: [{loss: 0.0}, {delay_ms: 20, loss: 0.2}]
