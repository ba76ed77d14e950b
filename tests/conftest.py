import os
import signal

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow") or os.environ.get("STAQ_RUN_SLOW") == "1":
        return
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)


@pytest.fixture(params=["mlp", "cnn", "dict", "batchnorm"])
def template(request: pytest.FixtureRequest):
    """A policy's network (see ``tests/templates.py``): every stack and policy property runs over each."""
    from templates import TEMPLATES

    return TEMPLATES[request.param]


@pytest.fixture
def ctrl_c_raises():
    """SIGINT handled by Python's default handler (``KeyboardInterrupt``) for the test. A shell's background job
    (``pytest &``, ``nohup``) inherits SIGINT ignored, which Python keeps: a test that sends itself a SIGINT
    would then see nothing arrive."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)
