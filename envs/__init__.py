"""Gymnasium environments (installed as vidar_world.envs)."""
