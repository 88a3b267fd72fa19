"""What a run is judged by, above both sides: the errors against the true state the paper plots
and the summary's figures (`metrics`), in bounded memory (`stats`), over blocks of steps that the
record also writes (`block`). Fed by the server node through a protocol (physics_server.node.
StepEvaluator), the way the record is; it knows the robot model and the task (coop.model), not
the physics engine and not the controller.

May import: coop.core, coop.wire, coop.model, coop.scenario (as types only: importing it loads
no agents module).
"""
