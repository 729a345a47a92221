"""Long-running processes: each is started with ``python -m services.nodes.NAME`` (by a manifest)."""
