"""Simulated world: MuJoCo scenes per task, interaction policies, dataset writer, sim service."""
