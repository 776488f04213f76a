"""PettingZoo modules for the wolfpack worlds (``world.pettingzoo.grid_transport``)."""
