"""Shared test settings: the seed of every random draw, and Hypothesis profiles.

* ``pytest --seed N`` (default 0) seeds the ``seed`` and ``rng`` fixtures; the seed is
  printed in pytest's report header, so a failure seen with another seed is reproduced
  with ``pytest --seed N``.
* Hypothesis runs derandomized by default (profile ``ci``: the same examples on every
  run and machine, no example database). ``HYPOTHESIS_PROFILE=explore pytest`` draws
  fresh examples (and more of them) to look for new failures; any failure found that way
  is added to the test as an ``@example``.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None, max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--seed",
        type=int,
        default=0,
        help="seed of the seed/rng fixtures (random starts, noise, states); default 0",
    )


def pytest_report_header(config: pytest.Config) -> str:
    profile = os.environ.get("HYPOTHESIS_PROFILE", "ci")
    return f"cbf_tune tests: --seed {config.getoption('--seed')}, hypothesis profile {profile!r}"


@pytest.fixture(scope="session")
def seed(request: pytest.FixtureRequest) -> int:
    """The ``--seed`` of this run (default 0); session-wide, so module fixtures use it too."""
    return int(request.config.getoption("--seed"))


@pytest.fixture
def rng(seed: int) -> np.random.Generator:
    """A numpy Generator seeded with ``--seed``."""
    return np.random.default_rng(seed)


@pytest.fixture(scope="module")
def protocol() -> str:
    """The EPICS protocol of a module's soft IOC (``tests/epics_support.py``): CA, unless the
    module imports ``protocols_fixture`` (CA and PVA)."""
    return "ca"
