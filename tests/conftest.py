"""Shared test set-up: single-threaded BLAS (2-core CI) and the built-in lab config."""

import os
import tempfile

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
# Labs the tests start claim their names here, never beside a developer's running demo.
os.environ["NSBLAB_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="nsblab-test-runtime-")

import pytest

from nsblab.config import Lab, load_config


@pytest.fixture
def paper_lab() -> Lab:
    return load_config("paper")
