"""Worlds and robot paths (``world``), the named scenario library (``library``) and the paper's
experiments reproduced in simulation (``paper``)."""
