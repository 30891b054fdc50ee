"""Task rooms (maze2d, fetch): each owns its data recipe, environments and protocols."""
from __future__ import annotations


def gymnasium_robotics():
    """``gymnasium_robotics``, imported without the notice it prints on every import about the AdroitHand envs'
    rewards (no task here uses them)."""
    try:
        from farama_notifications import notifications

        notifications.pop("gymnasium_robotics", None)
    except ImportError:
        pass
    import gymnasium_robotics as module

    return module
