"""The task reference, now coop.model.trajectory (the layer both sides import): these names are
kept here for the modules that still import them from agents (agents.controller,
agents.compiled, coop.scenario.scenarios), which their owners move to coop.model."""

from coop.model.trajectory import PiecewiseReference, Segment, smoothstep7

__all__ = ["PiecewiseReference", "Segment", "smoothstep7"]
