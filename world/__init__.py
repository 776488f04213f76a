"""Worlds: the rules of the grid transport task, its layouts, the exact solver, PettingZoo
modules and (as the only Zenoh-facing module) the world server."""
