"""Decentralised learners: the modified WoLF-PHC of the paper (eqs. 10-15) and its snapshots."""

from learner.snapshot import SnapshotError
from learner.wolf_phc import WoLFPHC, WoLFPHCConfig

__all__ = ["SnapshotError", "WoLFPHC", "WoLFPHCConfig"]
