"""Stages, caching and resume."""
