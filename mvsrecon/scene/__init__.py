"""The in-memory scene: views, cameras, depth ranges and source-view lists."""
from .model import Scene, View

__all__ = ["Scene", "View"]
