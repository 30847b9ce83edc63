import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def data_root() -> Path:
    root = Path(os.environ.get("TRAJBENCH_DATA", Path(__file__).parents[2] / "shared/data"))
    if not (root / "eth_ucy").is_dir():
        pytest.skip("benchmarks need the ETH/UCY data (set TRAJBENCH_DATA)")
    return root
