"""Shared test set-up: single-threaded BLAS (2-core CI) and the built-in lab config."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest

from nsblab.config import Lab, load_config


@pytest.fixture
def paper_lab() -> Lab:
    return load_config("paper")
