"""Flights you can look at: MCAP recordings and a live Foxglove view (recorder), reading them back (reader), and a
video of what the tracker saw and decided (video). docs/visualize.md says how to use them."""

from .recorder import TOPICS, EventLike, RecordedEvent, Recorder, RecorderError, RecorderParams

__all__ = ["TOPICS", "EventLike", "RecordedEvent", "Recorder", "RecorderError", "RecorderParams"]
