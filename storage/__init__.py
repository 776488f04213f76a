"""Run-directory storage, low in the house: what a run leaves on disk (snapshots, checkpoints,
episodes, stats) and the atomic write every writer uses.  Imports only the standard library
and :mod:`learner`."""
