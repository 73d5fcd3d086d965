"""The ``lineslam`` command: :func:`main` (the ``[project.scripts]`` entry and ``python -m
slam.cli``), the parser in :mod:`slam.cli.parser`, one thin function per command in
:mod:`slam.cli.commands`."""

from slam.cli.commands import _config, _live_slam, main
from slam.cli.parser import build_parser, package_version

__all__ = ["build_parser", "main", "package_version", "_config", "_live_slam"]
