"""Sub-commands of ``bone-cosim`` (see :mod:`orchestrator.cli`)."""
