"""labctl: instrument control and acquisition for creeping avalanches in micro-drums.

Angles are degrees and times are seconds at every user-facing edge; the physics inside
works in radians and SI units, and says so in its names.

``__version__`` is read from the installed package's metadata (the one version is in
``pyproject.toml``); see :mod:`labctl.version`.
"""

from labctl.version import package_version

__version__ = package_version()
