"""The recorder: every message of a run into an MCAP file, the error curves
live to rerun (and to Foxglove with ``--foxglove``), and the tools on recordings.

- ``record``: the recording process (``python -m recorder``, ``dbmc record``): its loop over
  ``options`` (the command line), ``ingest`` (each message checked, written, handed to the
  live view; ``summaries``: the per-round counts and the recent rounds ``recorder/heard``
  answers from), ``watch`` (the orchestrator's token) and ``foxglove_server``
- ``mcaplog``: a recording written in the MCAP layout of ``dbmc_io.layout``
- ``writer``: the two MCAP writers (foxglove-sdk's native one, the ``mcap`` package's)
- ``live``: rounds assembled from states, errors against the truth in force
- ``stream``: rerun sinks, blueprint, batched logging; ``LiveView`` ties them together
- ``viewer``: the rerun viewer as a process (display, CLI, the web viewer on loopback)
- ``info``, ``replay``, ``view``: ``dbmc info``, ``dbmc replay``, ``dbmc view``
  (recordings read with ``dbmc_io.reader``)
- ``feed``: a run published on Zenoh like a swarm does (replay, tests, benchmark)
"""
