"""Cached visibility store and detector pipeline stages: sweeps -> store -> loader."""
