"""How a run is made: the in-process loop (`inprocess`), the launcher of the distributed run
(`launcher`, with its child processes `children`, routers `routers` and the watch over them
`watch`), real-time scheduling of its processes (`priority`), sweeps (`sweep`; on a Dask
cluster: `cluster`), replay (`replay`), the certificates of a TLS run (`certs`) and the terminal
output (`console`). The commands that use them are coop.cli's; the benchmarks are coop.bench's.

May import: everything below the command line (coop.cli, coop.bench and cli.py import it).
"""
