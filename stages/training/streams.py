"""The named random streams of a training run, and the one an A/A arm draws anew.

Every random draw of a run comes from one of these streams, each a function of the run's
``engine.seed`` (in the DAG: the seed chain) and of nothing that differs between methods:

=============  ===========================================================================
``order``      the batch order: one permutation of the training samples per epoch
               (:func:`stages.training.data.epoch_permutation`, tag ``_ORDER_TAG``)
``sample``     each sample's own draws, seeded from its stream position
               (:func:`stages.training.data.sample_seed`): the augmentation (flip, colour
               jitter, in that order) and then, for methods with a GAN prior, the unpaired
               day frame (stages/datasets/triplets.py), so a method that draws a day frame
               does not shift another method's augmentation
``step``       the training step's global torch / numpy / python RNGs, seeded once at the
               start of a fresh run (:func:`stages.training.engine._rank_seed`): anything a
               method draws while it trains from the global generators
``calibration``  the fixed batches of precise BN (:func:`stages.training.data.calibration_indices`)
=============  ===========================================================================

Methods that draw inside their own step use private generators seeded from ``engine.seed``
(RNW's image pool, the denoiser's refinement draws), which share nothing with these streams.
Because the streams are keyed by (seed, position) and not by the number of draws before them,
every night method of one seed chain sees the same batches, the same augmentation and the same
calibration batches: common random numbers, by construction (tests/test_training_streams.py).

An A/A arm (variant ``<v>_aa``) is ``<v>`` with ``engine.redraw_stream`` naming one stream of
:data:`REDRAWABLE`: that stream is drawn from :func:`redrawn_seed` instead of ``engine.seed``,
every other stream stays shared, so the A/A difference measures the noise that stream alone
makes (docs/benchmark_design.md).
"""
from __future__ import annotations

import numpy as np

#: streams an A/A arm may draw anew ("" = none); calibration stays shared, so that both arms are
#: validated on the same batches
REDRAWABLE = ("", "order", "sample", "step")
_REDRAW_TAG = 0xAA


def redrawn_seed(seed: int) -> int:
    """The seed a redrawn stream uses in place of ``seed`` (a 32-bit function of ``seed``)."""
    return int(np.random.SeedSequence([int(seed), _REDRAW_TAG]).generate_state(1, dtype=np.uint32)[0])


def stream_seed(cfg, stream: str) -> int:
    """The seed of ``stream`` for a run of :class:`~stages.training.engine.TrainConfig` ``cfg``:
    ``cfg.seed``, or :func:`redrawn_seed` of it when ``cfg.redraw_stream`` names ``stream``."""
    if stream not in REDRAWABLE[1:] and stream != "calibration":
        raise ValueError(f"stream_seed: unknown stream {stream!r}; streams: {list(REDRAWABLE[1:]) + ['calibration']}")
    return redrawn_seed(cfg.seed) if getattr(cfg, "redraw_stream", "") == stream else int(cfg.seed)
