"""DBMC core: graphs, truth, gains, the update kernel, perturbations, links,
the reference simulator, theorem checks, the wire format and key expressions.

Everything in this package is pure: no sockets, files or clocks. The agent
hosts, the orchestrator, the recorder and the CLI are the shell around it.
"""

from dbmc.errors import DbmcError

__all__ = ["DbmcError"]
__version__ = "0.1.0"
