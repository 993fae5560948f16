"""Example TriFinger policies without learning: a scripted pusher and a hold-still lifter."""

from .policies import HoldStillLiftPolicy, ScriptedPushPolicy

__all__ = ["HoldStillLiftPolicy", "ScriptedPushPolicy"]
