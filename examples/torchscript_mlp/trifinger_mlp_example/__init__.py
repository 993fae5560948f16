"""Example TriFinger policies that run a TorchScript MLP shipped as package data."""

from .policies import TorchScriptLiftPolicy, TorchScriptPushPolicy

__all__ = ["TorchScriptLiftPolicy", "TorchScriptPushPolicy"]
