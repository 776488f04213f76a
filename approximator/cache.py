"""The approximator service's answers, kept per method and model version: a state is computed
once per model version however many agents ask for it, and however often.

An entry is one state's answer, every agent's action and the distance to the nearest
training state, exactly as the model gave it.  A method's entries belong to one model
version: asking with another version (a new fit) drops them.  At most ``max_states`` states
are kept per method; past that the oldest entries go first.  ``max_states=0`` keeps nothing
(every query computed, as before the cache).  Thread-safe: act queries may arrive on several
threads at once.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

State = tuple[int, ...]
Entry = tuple[tuple[int, ...], float]  # (one action per agent, distance)

DEFAULT_STATES = 32768
"""States kept per method by default: some 10 MiB; the paper's grid has 28,224 joint states."""


class AnswerCache:
    def __init__(self, max_states: int = DEFAULT_STATES) -> None:
        if max_states < 0:
            raise ValueError(f"max_states must be >= 0, got {max_states}")
        self.max_states = max_states
        self._by_method: dict[str, tuple[int, dict[State, Entry]]] = {}
        self._lock = threading.Lock()
        self.hits = 0  # states answered from the cache
        self.misses = 0  # states the model computed

    def lookup(self, method: str, version: int, states: Sequence[State]) -> list[Entry | None]:
        """The cached entry of every state (None where there is none for this version)."""
        with self._lock:
            held = self._by_method.get(method)
            if held is None or held[0] != version:
                return [None] * len(states)
            get = held[1].get
            return [get(s) for s in states]

    def store(self, method: str, version: int, states: Sequence[State], entries: Sequence[Entry]):
        """Keep ``entries`` (one per state) as ``method`` version ``version``'s answers; a
        different version than the one held drops the held entries first."""
        if not self.max_states:
            return
        with self._lock:
            held = self._by_method.get(method)
            if held is None or held[0] != version:
                held = self._by_method[method] = (version, {})
            entries_of = held[1]
            for s, e in zip(states, entries, strict=True):
                entries_of[s] = e
            excess = len(entries_of) - self.max_states
            if excess > 0:  # dicts keep insertion order: the oldest come first
                oldest = iter(entries_of)
                for s in [next(oldest) for _ in range(excess)]:
                    del entries_of[s]

    def count(self, hits: int, misses: int) -> None:
        with self._lock:
            self.hits += hits
            self.misses += misses

    def size(self, method: str) -> int:
        with self._lock:
            held = self._by_method.get(method)
            return 0 if held is None else len(held[1])

    def clear(self) -> None:
        """Forget every answer (the world's space changed)."""
        with self._lock:
            self._by_method.clear()
