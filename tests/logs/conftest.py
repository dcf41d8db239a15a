from pathlib import Path

import pytest

from tests.support.logs import write_small_log


@pytest.fixture
def small_log(tmp_path) -> Path:
    return write_small_log(tmp_path / "log")
