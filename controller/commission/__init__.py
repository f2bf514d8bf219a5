"""Commissioning a robot: ``helrr robot commission --device FILE`` (docs/commissioning.md)."""
