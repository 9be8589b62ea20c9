"""Image retrieval for matching: a vocabulary tree built from the footage's own SIFT descriptors.

COLMAP's retrieval matcher (`match_vocabtree`, and the loop detection of `match_sequential`) needs
a vocabulary tree file; left unset, COLMAP downloads a default one, and nothing here may reach the
network at run time. So the tree is trained here, offline, on the database being matched: an even
sample of every image's descriptors (at most MAX_TRAINING_DESCRIPTORS), clustered by pycolmap's
`VisualIndex.build` (faiss k-means) into a power of two of visual words, about
DESCRIPTORS_PER_WORD training descriptors a word, written next to the database. One thread and a
fixed seed: the same database gives the same tree, byte for byte (several k-means threads do not).

Measured on the 29 Lund photographs (1024x768, 103k descriptors; pairs with at least 15 verified
inliers found by exhaustive matching: 156, of which 39 with 100 or more): 10 retrievals per
image found 94 / 96 / 100 of the 156 and 29 / 39 / 38 of the 39 strong ones with 256 / 1024 / 4096
words, built in 2.7 / 11.7 / 43.7 s (COLMAP's own 100 k-means iterations in 3 rounds took 140 s
for 1024 words, against 12 s for 20 in one; their retrievals were not compared).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FarsightError

log = logging.getLogger(__name__)

MAX_TRAINING_DESCRIPTORS = 100_000
"""the tree is trained on at most this many descriptors, sampled evenly over the images (1024
words). On the bench's 300-frame circuit 250k (2048 words) / 100k / 50k (512) built in 59 / 13 /
3.5 s and gave the same matching: 2972 / 2984 / 3015 pairs verified, 300/300 registered, centres
0.116% / 0.120% / 0.110% of the extent from the truth; on the Lund photographs 256 words lost a
quarter of the strongest pairs (below), so not fewer than 1024"""
DESCRIPTORS_PER_WORD = 64
"""training descriptors per visual word (faiss wants at least 39 per centroid)"""
MIN_WORDS, MAX_WORDS = 256, 8192
KMEANS_ITERATIONS = 20
EMBEDDING_DIM = 64
"""bits of the Hamming embedding each word keeps of a descriptor (COLMAP's default)"""


@dataclass(frozen=True)
class Vocabulary:
    path: Path
    words: int
    images: int
    training_descriptors: int
    seconds: float

    def report(self) -> dict:
        return {
            "words": self.words,
            "images": self.images,
            "training_descriptors": self.training_descriptors,
            "seconds": round(self.seconds, 3),
        }


def word_count(training_descriptors: int) -> int:
    """The visual words for a tree trained on this many descriptors: the largest power of two with
    DESCRIPTORS_PER_WORD of them a word, within MIN_WORDS..MAX_WORDS."""
    words = MIN_WORDS
    while words * 2 <= MAX_WORDS and words * 2 * DESCRIPTORS_PER_WORD <= training_descriptors:
        words *= 2
    return words


def training_sample(per_image: list[np.ndarray], limit: int = MAX_TRAINING_DESCRIPTORS) -> np.ndarray:
    """At most `limit` descriptors (float32 rows), the same share of every image's (evenly strided
    through each image's rows, so no image's features crowd out another's)."""
    total = sum(len(d) for d in per_image)
    share = min(1.0, limit / max(total, 1))
    parts = []
    for d in per_image:
        take = min(len(d), int(np.ceil(len(d) * share)))
        if take:
            parts.append(d[np.linspace(0, len(d) - 1, take).round().astype(int)])
    sample = np.concatenate(parts) if parts else np.zeros((0, 128), np.uint8)
    return sample[:limit].astype(np.float32)


def build_vocabulary(database: Path, out_path: Path, seed: int) -> Vocabulary:
    """Train a vocabulary tree on the SIFT descriptors in `database` and write it to `out_path`
    (through a temporary name: an interrupted build leaves no tree that looks finished)."""
    import pycolmap

    t0 = time.perf_counter()
    db = pycolmap.Database.open(str(database))
    try:
        per_image = [db.read_descriptors(image.image_id).data for image in db.read_all_images()]
    finally:
        db.close()
    sample = training_sample(per_image, MAX_TRAINING_DESCRIPTORS)
    words = word_count(len(sample))
    if len(sample) < MIN_WORDS * 39:
        raise FarsightError(
            f"retrieval matching: only {len(sample)} SIFT features in {len(per_image)} images, too few to "
            f"train a vocabulary of {MIN_WORDS} words (at least {MIN_WORDS * 39}); use --matcher exhaustive"
        )
    pycolmap.set_random_seed(seed)
    index = pycolmap.VisualIndex.create(sample.shape[1], EMBEDDING_DIM)
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words = words
    options.num_iterations = KMEANS_ITERATIONS
    options.num_rounds = 1
    options.num_threads = 1  # several k-means threads give another tree from run to run
    log.info("training a vocabulary of %d words on %d descriptors", words, len(sample))
    index.build(options, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, sample))
    out_path = Path(out_path)
    partial = out_path.with_name(out_path.name + ".partial")
    index.write(partial)
    os.replace(partial, out_path)
    return Vocabulary(out_path, words, len(per_image), len(sample), time.perf_counter() - t0)
