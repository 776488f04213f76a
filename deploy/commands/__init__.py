"""The ``wolfpack`` commands, one module each (or a few related ones): each registers its
sub-parsers (``add_<command>``) and holds its ``cmd_<command>``; :mod:`deploy.cli` puts
them together."""
