"""The ``wolfpack`` command line, the in-process trainer, the launcher, run specs and Zenoh
configs."""
