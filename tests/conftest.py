"""Suite-wide settings."""

from __future__ import annotations


def pytest_configure(config):
    # The parts' collision decompositions (sim_backend/user_objects.py) go to a folder of this session, not to
    # the user's cache; commands the tests start inherit it.
    import os
    import tempfile

    os.environ["BINPICK_CACHE_DIR"] = tempfile.mkdtemp(prefix="binpick-test-cache-")
    # One intra-op thread: the networks in the tests are tiny, and on a 2-core machine shared with other
    # processes torch's thread barriers stall (a 250-step overfit went from seconds to minutes under load).
    import torch

    torch.set_num_threads(1)
