"""The model of the task both sides share: the robot model (URDF -> Pinocchio, its frames,
inverse kinematics: `robot`) and the task reference sigma_d(t) (`trajectory`). The controller
(agents), the scenario (coop.scenario: the layout's inverse kinematics) and the evaluation of a
run (coop.evaluation) import it; the physics (MuJoCo) does not need it.

May import: coop.core (numpy and pinocchio: no IO libraries).
"""
