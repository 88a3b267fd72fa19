"""What a run is: topology files (`topology`, the one YAML reader), where the robots stand and
how they hold the box (`layout`), the paper's case studies (`scenarios`: ScenarioOptions ->
Scenario, and each robot's AgentConfig), the sizes of its messages (`sizes`), experiment files
and sweeps (`experiment`).

May import: coop.core, coop.wire, agents (its math: tasks, the robot model).
"""
