"""The recorder: every message of a run into an MCAP file, the error curves
live to rerun (and to Foxglove with ``--foxglove``), and the tools on recordings.

- ``record``: the recording process (``python -m recorder``, ``dbmc record``): its loop over
  ``options`` (the command line), ``ingest`` (each message checked, written, handed to the
  live view; ``summaries``: the per-round counts and the recent rounds ``recorder/heard``
  answers from), ``watch`` (the orchestrator's token) and ``foxglove_server``
- ``mcaplog``: the MCAP layout (topics, JSON schemas, times, metadata), defined once
- ``writer``: the two MCAP writers (foxglove-sdk's native one, the ``mcap`` package's)
- ``live``: rounds assembled from states, errors against the truth in force
- ``stream``: rerun sinks, blueprint, batched logging; ``LiveView`` ties them together
- ``reader``: one streaming pass over a recording, also an unfinished one; or its
  summary and non-state channels alone (``dbmc info``'s fast path)
- ``info``, ``replay``, ``view``: ``dbmc info``, ``dbmc replay``, ``dbmc view``
- ``graph``: the run's graph, recorded so a recording is self-contained
- ``feed``: a run published on Zenoh like a swarm does (replay, tests, benchmark)
"""
