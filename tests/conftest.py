import sys
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="module")
def client(server):
    """An HTTP client of the module's live ``server`` fixture."""
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c
