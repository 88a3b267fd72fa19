"""What a run leaves behind: the per-step record (`record`), run directories (`rundir`),
CSV export (`export`), the paper's figures (`plots`) and the video (`render`).

May import: coop.core, coop.wire, coop.scenario, physics_server (the work-cell, to render).
"""
