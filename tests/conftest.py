import random
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))


@pytest.fixture(autouse=True)
def _restore_rng():
    """Each test starts from, and leaves behind, the same global RNG state."""
    torch_state, py_state = torch.get_rng_state(), random.getstate()
    torch.manual_seed(0)
    yield
    torch.set_rng_state(torch_state)
    random.setstate(py_state)
