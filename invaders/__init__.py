"""The ``invaders`` application: its command line (:mod:`invaders.cli`) over ``analysis``,
``models`` and ``collector``."""
