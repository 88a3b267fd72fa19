# Section VII, case 2 of Marino (2018): the box grasped from the start is moved, lifted and
# turned while the robots squeeze it to h_int_d, under interaction control. Perfect links.
version: 1
name: paper_case2
description: squeeze and move, interaction control, ring of 4, perfect links (Figs. 8-10)
scenario: case2
topology: ring4
seconds: 20
control: interaction
noise: true
seed: 0
# The printed gains (Section VII); K_pi = 150 I adapts too slowly to settle within the run
# (docs/NOTES.md); the defaults use K_pi = 1 I.
gains: {k_pi: 150.0, reference_law: paper}
