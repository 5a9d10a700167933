"""Where the package's parameter files are: ``config/loom.yaml`` and ``config/controller.yaml``.

On a ROS 2 install (``colcon build``) they are in the package's share directory, found through
the ament index; in a source checkout installed with ``pip install -e`` they are in the
repository's ``config/``; a plain ``pip install`` puts them under ``<prefix>/share/beatup``.
"""

from __future__ import annotations

from pathlib import Path
import sys

__all__ = ['config_file']

PACKAGE = 'beatup'


def _candidates() -> list[Path]:
    found = []
    try:
        from ament_index_python.packages import get_package_share_directory
        found.append(Path(get_package_share_directory(PACKAGE)) / 'config')
    except (ImportError, LookupError, ValueError, OSError):
        pass
    found.append(Path(__file__).resolve().parents[2] / 'config')  # source checkout
    found.append(Path(sys.prefix) / 'share' / PACKAGE / 'config')
    return found


def config_file(name: str) -> Path:
    """Return the path of the parameter file ``name`` (e.g. ``'loom.yaml'``)."""
    for folder in _candidates():
        path = folder / name
        if path.is_file():
            return path
    places = ', '.join(str(c) for c in _candidates())
    raise FileNotFoundError(f'{name} not found in {places}')
