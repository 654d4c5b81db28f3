"""The recorder: every message of a run into an MCAP file, the error curves
live to rerun, and the tools on recordings.

- ``record``: the recording process (``python -m recorder``, ``dbmc record``)
- ``mcaplog``: the MCAP layout (topics, JSON schemas, times, metadata), defined once
- ``live``: rounds assembled from states, errors against the truth in force
- ``stream``: rerun sinks, blueprint, batched logging; ``LiveView`` ties them together
- ``reader``: one streaming pass over a recording, also an unfinished one
- ``info``, ``replay``, ``view``: ``dbmc info``, ``dbmc replay``, ``dbmc view``
- ``graph``: the run's graph, recorded so a recording is self-contained
- ``feed``: a run published on Zenoh like a swarm does (replay, tests, benchmark)
"""
