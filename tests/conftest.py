"""Suite-wide settings."""

from __future__ import annotations


def pytest_configure(config):
    # One intra-op thread: the networks in the tests are tiny, and on a 2-core machine shared with other
    # processes torch's thread barriers stall (a 250-step overfit went from seconds to minutes under load).
    import torch

    torch.set_num_threads(1)
