"""train — the application layer: the ``cfw`` CLI and its training, tuning and reproduction entry points."""
