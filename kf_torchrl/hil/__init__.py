"""Human-in-the-loop control: interveners that override a policy (scripted in simulation, teleoperated on a robot)."""

from .devices import (
    DEFAULT_KEY_MAP,
    EventQueue,
    EventSource,
    GamepadIntervener,
    KeyboardIntervener,
    PygameJoystickSource,
    PynputKeyboardSource,
    SpaceMouseSource,
)
from .intervention import (
    Intervener,
    InterventionBudget,
    InterventionConfig,
    InterventionPolicy,
    ScriptedIntervener,
)

__all__ = [
    "Intervener",
    "InterventionPolicy",
    "InterventionConfig",
    "InterventionBudget",
    "ScriptedIntervener",
    "EventSource",
    "EventQueue",
    "KeyboardIntervener",
    "GamepadIntervener",
    "DEFAULT_KEY_MAP",
    "PynputKeyboardSource",
    "PygameJoystickSource",
    "SpaceMouseSource",
]
