"""Bounded records: what a tracker and its controller log stays bounded in a long session,
and is exact for runs shorter than the bound."""
import numpy as np
import pytest

from physics.records import Recent, Samples


def test_samples_keep_every_value_while_under_capacity():
    s = Samples(capacity=8, above=2.5)
    s.extend([3.0, 1.0, 2.0])
    assert s.exact and len(s) == 3
    np.testing.assert_array_equal(s.values(), [3.0, 1.0, 2.0])
    assert s.max == 3.0 and s.exceed_fraction() == pytest.approx(1 / 3)


def test_samples_past_capacity_hold_a_uniform_sample_and_exact_counts():
    rng = np.random.default_rng(1)
    stream = rng.uniform(0.0, 1.0, 50_000)
    s = Samples(capacity=2_000, above=0.9)
    s.extend(stream)
    kept = s.values()
    assert len(kept) == 2_000 and not s.exact and len(s) == 50_000
    assert s.max == stream.max()
    assert s.exceed_fraction() == np.mean(stream > 0.9)          # exact, not sampled
    # A uniform sample of the whole stream: its median and 95th percentile near the stream's.
    assert np.median(kept) == pytest.approx(np.median(stream), abs=0.03)
    assert np.percentile(kept, 95) == pytest.approx(np.percentile(stream, 95), abs=0.02)
    # The late part of the stream is represented, not just the first 2,000 values.
    late = Samples(capacity=500)
    late.extend(np.r_[np.zeros(10_000), np.ones(10_000)])
    assert 0.4 < late.values().mean() < 0.6


def test_samples_reproduce_and_reject_a_useless_capacity():
    a, b = Samples(capacity=10), Samples(capacity=10)
    for s in (a, b):
        s.extend(range(1_000))
    np.testing.assert_array_equal(a.values(), b.values())
    assert Samples().exceed_fraction() is None and not Samples()
    with pytest.raises(ValueError, match="capacity"):
        Samples(capacity=0)


def test_recent_keeps_the_newest_entries_with_their_absolute_index():
    r = Recent(keep=3)
    for i in range(100):
        r.append(i)
    assert r.total == 100
    assert 3 <= len(r) < 6 and list(r)[-1] == 99 and r[-1] == 99
    assert r.at(98) == 98 and r.at(99) == 99
    with pytest.raises(IndexError, match="not kept"):
        r.at(10)
    everything = Recent(range(5))
    everything.append(5)
    assert list(everything) == list(range(6)) and everything.total == 6
    with pytest.raises(ValueError, match="keep"):
        Recent(keep=0)
