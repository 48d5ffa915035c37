"""The report tests' fixtures."""

import pytest


@pytest.fixture
def mpl_closed():
    """Every figure closed after the test; the report code itself must leave none open
    (it uses matplotlib's object API, never pyplot's global figures)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    before = set(plt.get_fignums())
    yield
    leaked = set(plt.get_fignums()) - before
    plt.close("all")
    assert not leaked, f"figures left open: {leaked}"
