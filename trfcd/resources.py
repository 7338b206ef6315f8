"""Where trfcd's data files live: the DBC, the config files and the scenarios.

In a source checkout (``pip install -e .``, the Makefile's venv) they are the repository's own ``dbc/`` and
``configs/``. A regular install (``pip install /path/to/trfcd`` into /opt/trfcd/venv) puts copies under
``<prefix>/share/trfcd/`` (pyproject's data-files), and these paths point there instead.
"""

from __future__ import annotations

import sys
from pathlib import Path

_SOURCE_ROOT = Path(__file__).resolve().parent.parent


def data_root() -> Path:
    """The folder holding ``dbc/`` and ``configs/``."""
    if (_SOURCE_ROOT / "dbc" / "trfcd.dbc").is_file():
        return _SOURCE_ROOT
    return Path(sys.prefix) / "share" / "trfcd"


DATA_ROOT = data_root()
DBC_FILE = DATA_ROOT / "dbc" / "trfcd.dbc"
CONFIG_DIR = DATA_ROOT / "configs"
SCENARIO_DIR = CONFIG_DIR / "scenarios"
