"""The wire contract: key expressions, versioned msgpack message schemas with validation,
and Zenoh session helpers.  Nothing outside this package builds key strings or packs
messages.  Import from the modules (bus.keys, bus.messages, bus.session, ...)."""
