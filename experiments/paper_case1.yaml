# Section VII, case 1 of Marino (2018): four UR5s on mobile bases pick a box, carry it 3 m and
# place it, under pure kinematic control with the paper's sensor noise. Perfect communication.
version: 1
name: paper_case1
description: pick and place, kinematic control, ring of 4, perfect links (the paper's Figs. 5-7)
scenario: case1
topology: ring4
seconds: 25
control: kinematic
noise: true
seed: 0
# The printed gains (Section VII); K_pi = 150 I adapts too slowly to settle within the run
# (docs/NOTES.md); the defaults use K_pi = 1 I.
gains: {k_pi: 150.0, reference_law: paper}
