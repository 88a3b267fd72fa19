"""The robot model, now coop.model.robot (the layer both sides import): these names are kept
here for the modules that still import them from agents (agents.controller, agents.gains,
coop.scenario.layout), which their owners move to coop.model."""

from coop.model.robot import add_offset_frame, base_se3, build_model, solve_ik, tool_frame_id

__all__ = ["add_offset_frame", "base_se3", "build_model", "solve_ik", "tool_frame_id"]
