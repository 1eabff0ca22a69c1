"""Visualisation of evaluation episodes (rerun recordings)."""

from moss_core.viz.rerun_recording import EpisodeRecorder, entities, read_series, standardise

__all__ = ["EpisodeRecorder", "entities", "read_series", "standardise"]
