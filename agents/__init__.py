"""Robots: the decision loop (observe, learn, act, snapshot) and, as the only Zenoh-facing
module, the agent process that puts it behind the bus."""
