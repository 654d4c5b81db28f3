"""File and machine I/O shared by every process package, below them all:

- ``files``: reading the user's input files and writing outputs safely
- ``scenario_args``: the scenario options of every command, the scenario and graph files loaded
- ``layout``: the MCAP layout of a recording (topics, schemas, metadata, continuation files)
- ``reader``: the one MCAP reader (every message, or a finished file's summary alone)
- ``integrity``: damage in a recording's bytes (chunk CRCs, framing, the summary's CRC and counts)
- ``graph``: the ``recorder/topology`` message, and the run's graph from it
- ``rebuild``: the run rebuilt from its recording (scenario, faults, trajectory)

The pure core ``dbmc`` stays free of it; ``dbmc_cli``, ``experiments`` and the
process packages call it. No Foxglove or rerun here: the orchestrator reads
recordings without loading the recorder's streaming libraries."""
