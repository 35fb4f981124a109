"""povl: trajectory prediction from observations of variable length and MPC highway merging."""

__version__ = "0.1.0"
