from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"


@pytest.fixture(scope="session")
def paper():
    from tools.config import load_scenario

    return load_scenario(CONFIG / "paper.yaml")
