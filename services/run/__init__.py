"""The run: the launcher of manifests and the orchestrator that drives the trials over Zenoh."""
