"""Foxglove: a recording Foxglove decodes (``apprentice export foxglove``) and a live view
(``apprentice view``), both from one scene builder (:mod:`services.tools.foxglove.scene`) and one
set of channels (:mod:`services.tools.foxglove.sdk`)."""
