"""Action approximators fitted on learned Q-tables (section 3.4): Nadaraya-Watson kernel
smoothing (eqs. 16-21, :mod:`~approximator.kernel`) and the MLP (eq. 22,
:mod:`~approximator.mlp`), trained on data from the agents' snapshots
(:mod:`~approximator.data`), built and loaded by :mod:`~approximator.models`; the service
that fits and answers over the bus (:mod:`~approximator.service`, the only Zenoh-facing
module besides its client, :mod:`~approximator.client`) and what it keeps on disk
(:mod:`~approximator.store`)."""
