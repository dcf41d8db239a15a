"""Session-scoped synthetic fixtures made with the project's own simulator (nothing is
downloaded). Logs are small (96x72 px, a few frames) so the suite stays fast."""

from __future__ import annotations

import os

# As in the CLI (vstrong.cli.main): passive OpenMP waiting, before torch is imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import tempfile
from pathlib import Path

import pytest

from tests.support.sim import make_sim_log

# Content hashes of weights are remembered under $XDG_CACHE_HOME; tests (and the CLI
# subprocesses they start, which inherit the environment) must not write into the user's
# home cache.
os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="vstrong-tests-xdg-")

# The default encoder backend ("auto") compiles each new encoder with OpenVINO when it is
# installed: a few seconds for every random test model. The suite pins torch; the tests of
# "auto" and "openvino" (tests/inference/test_backends.py, the CLI's) unset or override it.
os.environ["VSTRONG_ENCODER_BACKEND"] = "torch"


@pytest.fixture(scope="session")
def sim_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("sim")


@pytest.fixture(scope="session")
def tiny_forest_log(sim_root) -> Path:
    """A 12-frame forest-trail log at 96x72 with labels, depth, poses and a BEV map."""
    return make_sim_log(sim_root, "forest-trail", frames=12, seed=0)


def pytest_collection_finish(session: pytest.Session) -> None:
    # The CLI tests' fork server imports torch and the CLI (about 2 s): start it while the
    # first tests run rather than when the first CLI test asks for it.
    if any(getattr(getattr(i, "module", None), "run_vstrong", None) for i in session.items):
        from tests.support.zygote import fork_server

        fork_server().start()
