"""RunningQuantile: the shield's adaptive risk threshold (a quantile of the risk critic's recent values)."""
import pytest
import torch

from torchrl_mpc.modules import RunningQuantile


def test_it_warns_on_about_one_minus_q_of_a_stationary_stream_whatever_its_scale():
    g = torch.Generator().manual_seed(0)
    for scale in (1e-3, 1.0):  # a critic's level of risk differs from plant to plant; the share does not
        rq = RunningQuantile(0.99, window=500)
        warns = torch.cat([rq.warn(torch.rand(1, generator=g) * scale) for _ in range(10500)])
        assert not warns[:500].any()  # no warning before the window is full
        assert 0.005 < warns[500:].float().mean() < 0.015  # 100 of 10,000 expected


def test_each_value_is_judged_against_the_values_before_it():
    rq = RunningQuantile(0.5, window=4, min_values=2)
    assert rq.threshold is None and rq.warn(torch.tensor([9.0, 9.0])).tolist() == [False, False]
    assert rq.threshold == 9.0
    assert rq.warn(torch.tensor([10.0, 1.0])).tolist() == [True, False]  # both against [9, 9]
    assert rq.threshold == pytest.approx(9.0)  # median of [9, 9, 10, 1]
    rq.warn(torch.tensor([1.0, 1.0, 1.0]))  # the window keeps the last 4 values: [1, 1, 1, 1]
    assert rq.threshold == 1.0
    state = rq.state_dict()
    again = RunningQuantile(0.5, window=4, min_values=2)
    again.load_state_dict(state)
    assert again.threshold == rq.threshold and torch.equal(again.state_dict()["values"], state["values"])


def test_a_batch_longer_than_the_window_keeps_its_last_values():
    rq = RunningQuantile(0.5, window=3)
    rq.warn(torch.arange(10.0))
    assert sorted(rq.state_dict()["values"].tolist()) == [7.0, 8.0, 9.0]


@pytest.mark.parametrize("kwargs, message", [
    (dict(quantile=1.0), "quantile must lie in"), (dict(quantile=0.0), "quantile must lie in"),
    (dict(quantile=True), "quantile must lie in"), (dict(quantile=0.9, window=0), "window must be"),
    (dict(quantile=0.9, window=10, min_values=11), "min_values must be"),
])
def test_bad_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RunningQuantile(**kwargs)


def test_a_value_that_is_not_finite_neither_warns_nor_spoils_the_window():
    rq = RunningQuantile(0.5, window=3)
    rq.warn(torch.tensor([1.0, 2.0, 3.0]))
    assert rq.warn(torch.tensor([float("nan"), float("inf"), 10.0])).tolist() == [False, True, True]
    assert rq.state_dict()["values"].tolist() == [2.0, 3.0, 10.0]
