from __future__ import annotations

import math

import pytest

from torchrl_protopool import GumbelSchedule, PushSchedule


def test_gumbel_schedule_shapes():
    ref, geo = GumbelSchedule(), GumbelSchedule(shape="geometric")
    assert ref(0) == geo(0) == (1.0, 1.0)  # epoch 0: plain softmax of the logits
    assert ref(15)[0] == pytest.approx(1000 * math.sqrt(0.5))  # the reference's shape
    assert ref(1)[0] > 180  # ... hard after one epoch
    assert geo(10)[0] == pytest.approx(10.0) and geo(15)[0] == pytest.approx(1000**0.5)
    for s in (ref, geo):
        assert s(30)[0] == 1000.0 and s(99)[0] == 1000.0
    with pytest.raises(ValueError, match="geometric"):
        GumbelSchedule(shape="linear")
    s = ref
    taus = [s(e)[1] for e in (0, 7, 8, 16, 40, 48, 56, 99)]
    assert taus[:3] == [1.0, 1.0, 0.8]
    assert taus[3] == pytest.approx(0.64)
    # × 0.8 every 8 epochs while above 0.3: 0.32768 > 0.3 gives one more step, then it stops
    assert taus[4] == pytest.approx(0.8**5) and taus[5] == pytest.approx(0.8**6)
    assert taus[6] == taus[7] == taus[5]


def test_projection_schedule():
    assert PushSchedule().epochs(100, 20) == [*range(10, 79, 2), 79]
    assert PushSchedule(final_only=True).epochs(10, 0) == [9]
    assert PushSchedule(final_only=True).epochs(10, 3) == [6]
    assert PushSchedule(start=2, every=3).epochs(10, 2) == [2, 5, 7]
    assert PushSchedule(start=2, every=3, stop=4).epochs(10, 2) == [2, 7]
