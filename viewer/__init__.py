"""What a run looks like: the viewer process, a bus to Rerun bridge (:mod:`~viewer.bridge`,
the only Zenoh-facing module) over plain drawing functions (:mod:`~viewer.draw`,
:mod:`~viewer.worlds`), and the PNG plots of runs and studies (:mod:`~viewer.plots`)."""
