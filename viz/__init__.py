"""Visualisation: rerun logging and matplotlib figures (see issue 5)."""
