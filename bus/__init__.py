"""The wire contract: key expressions (:mod:`bus.keys`, with the access grants derived from
them in :mod:`bus.acl`), versioned msgpack messages (the codec :mod:`bus.codec` and the
families listed in :mod:`bus.messages`) and Zenoh session helpers.  Nothing outside this
package builds key strings or packs messages."""
