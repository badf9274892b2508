"""One way to derive a random stream: `stream(seed, purpose, *index)` -> a numpy Generator.

Every random choice draws from a stream named by a registered purpose (a collection's episode i, a retry of it,
the train/validation split, a suite task's scene, an evaluation run's planner), so streams of different purposes
never coincide and a result depends only on (seed, purpose, index). The entropy handed to numpy's SeedSequence
is [seed, *index, word], where `word` is the purpose's fixed number below: unique by construction (checked at
import), unlike a hash of the name (a sum of character codes, as used before, collides for anagrams). The words
are the salts the stages used before this module existed, so recorded datasets and results are drawn the same
(the trainers used the bare seed: their purpose has no word).
"""

from __future__ import annotations

import zlib

import numpy as np

MAX_RETRIES = 9  # task sources draw a failed demonstration again at most this many times

PURPOSES: dict[str, int | None] = {
    "episode": sum(map(ord, "episode")),  # episode i of a collection: its scene and its actions
    **{f"retry{k}": sum(map(ord, f"episode/attempt{k}")) for k in range(1, MAX_RETRIES + 1)},  # the k-th new draw of it
    "split": 1,  # which episodes a trainer holds out
    "task": 7,  # a suite task's scene
    "planner": 1234,  # an evaluation run's method (CEM samples, proposal draws)
    "train": None,  # a trainer's batches and augmentations: [seed] alone, as before this module (checkpoints resume alike)
}
if len(set(PURPOSES.values())) != len(PURPOSES):  # (one purpose at most has no word)
    raise RuntimeError("two purposes share a word; every purpose needs its own")


def stream(seed: int, purpose: str, *index: int) -> np.random.Generator:
    """The generator of (seed, purpose, index...): independent of every other such triple and of the run's history."""
    if purpose not in PURPOSES:
        raise KeyError(f"unknown random-stream purpose {purpose!r}; valid purposes: {', '.join(PURPOSES)}")
    word = PURPOSES[purpose]
    if word is None and index:  # [seed, i] is another purpose's [seed, word]
        raise ValueError(f"the {purpose!r} stream takes no index")
    return np.random.default_rng([seed, *index] + ([] if word is None else [word]))


def named_seed(name: str, index: int) -> int:
    """A seed fixed by a name (a task's), so run `index` of it does not depend on where the name is listed."""
    return zlib.crc32(name.encode()) + index
