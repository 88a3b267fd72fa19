"""The project's foundations: errors (one root, one subclass per concern), typed configuration
with the paper's values as defaults, the one module for rotation conventions, the robot-type
registry (the generated URDFs), small shared types.

May import: nothing of the project (numpy and pydantic only: no IO libraries).
"""
