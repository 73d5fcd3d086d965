"""Worlds, robot paths and the named scenario library (see issue 3)."""
