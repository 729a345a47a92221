"""Foxglove: a recording Foxglove decodes (``apprentice export foxglove``) and a live view
(``apprentice view``), both from one scene builder (:mod:`services.foxglove.scene`) and one
set of channels (:mod:`services.foxglove.sdk`)."""
