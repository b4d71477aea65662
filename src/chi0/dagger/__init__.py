"""DAgger collection: heuristic failure-state recoveries, standard policy + expert, real-robot events.

See docs/dagger.md. The recorder under all of it is crash-safe: every finished episode is durable
on disk before the next starts.
"""

from chi0.dagger.collect import (
    CollectResult,
    DaggerCollectConfig,
    InterruptibleRobot,
    check_policy_matches,
    collect,
)
from chi0.dagger.detect import DetectorConfig, FailureDetector, progress_signal
from chi0.dagger.events import Event, InterventionSession, KeyboardEvents, ScriptedEvents, State
from chi0.dagger.recorder import EpisodeRecorder, features_from_observation

__all__ = [
    "CollectResult",
    "DaggerCollectConfig",
    "DetectorConfig",
    "EpisodeRecorder",
    "Event",
    "FailureDetector",
    "InterruptibleRobot",
    "InterventionSession",
    "KeyboardEvents",
    "ScriptedEvents",
    "State",
    "check_policy_matches",
    "collect",
    "features_from_observation",
    "progress_signal",
]
