"""Test-session settings shared by every package's tests."""

from __future__ import annotations

import torch

# One intra-op thread: tests often run beside a worker process on a 2-core machine, where two
# OpenMP threads per process make every parallel region wait for a descheduled thread.
torch.set_num_threads(1)
