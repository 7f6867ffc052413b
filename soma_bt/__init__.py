"""soma-bt: a behaviour-tree task executive that singulates the seven Soma-cube pieces."""

__version__ = "0.1.0"
