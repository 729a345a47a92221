"""MCAP recorder (``apprentice record``, ``python -m services.nodes.recorder``) and the recording reader.

:mod:`.core` writes, :mod:`.reader` reads (truncated files included),
:mod:`.filters` selects keys, :mod:`.service` is the process.
"""
