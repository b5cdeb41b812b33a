"""Moving batches: the incremental mean equals the direct mean, whatever the batch size."""

from __future__ import annotations

import numpy as np

from service.detection.batches import MovingBatches, direct_batch_mean


def test_incremental_batch_mean_equals_direct_mean() -> None:
    rng = np.random.default_rng(3)
    mats = rng.gamma(2.0, 1.0, size=(157, 6, 9))
    feats = rng.normal(size=(157, 3))
    mb = MovingBatches.empty(batch_sizes=(5, 20, 50), cell_shape=(6, 9), n_features=3)
    mb.refresh_every = 40  # exercise the periodic recomputation too
    for k in range(mats.shape[0]):
        mb.push(mats[k], feats[k])
        for i, b in enumerate(mb.batch_sizes):
            if k + 1 >= b:
                assert mb.available(i)
                np.testing.assert_allclose(
                    mb.mean(i), direct_batch_mean(mats, end=k, batch_size=b), rtol=1e-12
                )
                np.testing.assert_allclose(
                    mb.feature_sums[i], feats[k - b + 1 : k + 1].sum(axis=0), rtol=1e-10, atol=1e-12
                )
            else:
                assert not mb.available(i)


def test_last_returns_oldest_first() -> None:
    mb = MovingBatches.empty(batch_sizes=(3,), cell_shape=(1, 1), n_features=1)
    for k in range(7):
        mb.push(np.full((1, 1), float(k)), np.zeros(1))
    np.testing.assert_array_equal(mb.last(3)[:, 0, 0], [4.0, 5.0, 6.0])
