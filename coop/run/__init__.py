"""How a run is made: the in-process loop (`inprocess`), the launcher of the distributed run
(`launcher`), sweeps (`sweep`), replay (`replay`), benchmarks (`bench`), and the body of each
CLI command (`commands`: cli.py only wires typer to these).

May import: everything.
"""
