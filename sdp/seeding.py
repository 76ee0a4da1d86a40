"""Seeds derived from (run seed, index): episode placements and per-call diffusion noise.

The evaluator places episode i of a run seeded s with `episode_seed(s, i)`; within an episode, policy
call j draws its noise from `episode_seed(episode seed, j)`. A client that sends that seed to
`POST /policy/{task}/act` (examples/closed_loop.py) therefore gets the actions the evaluator's
in-process policy computes, and the same episode.
"""

from __future__ import annotations

import numpy as np


def episode_seed(seed: int, index: int) -> int:
    """The seed of item `index` of a run seeded `seed` (a 32-bit int, distinct across (seed, index))."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])
