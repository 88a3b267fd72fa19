"""How a run is made: the in-process loop (`inprocess`), the launcher of the distributed run
(`launcher`), sweeps (`sweep`), replay (`replay`), benchmarks (`bench`; the native floor,
`native`; the chaos drill, `chaos`), the certificates of a TLS run (`certs`), the terminal
output (`console`), and the body of each CLI command (`commands`: cli.py only wires typer to
these).

May import: everything.
"""
