"""Policies and planners (installed as vidar_world.policies)."""
