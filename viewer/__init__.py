"""Bus to Rerun bridge and report plots.  Reserved for the viewer issue."""
