"""protocol.task_spec: the six descriptor kinds, and bad descriptors refused
with ValueErrors that say what is wrong."""

import math

import pytest

from ccqd_client.protocol import DESCRIPTOR_KINDS, box_space, descriptor_spec, task_spec


def spec(**descriptor):
    d = {"kind": "mean", "low": [-1.0, 0.0], "high": [1.0, 5.0], "names": ["a", "b"]}
    d.update(descriptor)
    return task_spec(
        name="t",
        observation_space=box_space([-1, -1], [1, 1]),
        action_space=box_space([-1], [1]),
        descriptor=d,
        reward_offset=1.0,
        default_episode_len=100,
        dt=0.01,
    )


@pytest.mark.parametrize("kind", ["feet_contact", "body_xy", "mean", "last", "max", "min"])
def test_every_kind_is_accepted_and_the_descriptor_is_normalised(kind):
    s = spec(kind=kind, low=[-1, 0], high=[1, 5])
    assert s["descriptor"] == {"kind": kind, "dim": 2, "low": [-1.0, 0.0], "high": [1.0, 5.0], "names": ["a", "b"]}
    assert all(isinstance(v, float) for v in s["descriptor"]["low"] + s["descriptor"]["high"])
    assert s["default_episode_len"] == 100 and s["reward_offset"] == 1.0


def test_the_kinds_are_exactly_the_protocols_six_each_documented():
    assert set(DESCRIPTOR_KINDS) == {"feet_contact", "body_xy", "mean", "last", "max", "min"}
    for k, meaning in DESCRIPTOR_KINDS.items():
        assert "episode descriptor" in meaning, k
        assert f'``"{k}"``' in descriptor_spec.__doc__, k


@pytest.mark.parametrize(
    "descriptor, message",
    [
        ({"kind": "median"}, "kind 'median' is not one of feet_contact, body_xy, mean, last, max, min"),
        ({"dim": 3}, "descriptor dim 3 but 2 low, 2 high and 2 names"),
        ({"dim": 0, "low": [], "high": [], "names": []}, "dim must be at least 1"),
        ({"low": [], "high": [], "names": []}, "dim must be at least 1"),
        ({"low": [-1.0]}, "descriptor dim 1 but 1 low, 2 high and 2 names"),
        ({"names": ["a"]}, "descriptor dim 2 but 2 low, 2 high and 1 names"),
        ({"names": ["a", 2]}, "names must be a list of strings"),
        ({"names": "ab"}, "names must be a list of strings"),
        ({"high": [1.0, math.inf]}, "descriptor 'b': bounds [0.0, inf] must be finite with low < high"),
        ({"low": [math.nan, 0.0]}, "descriptor 'a': bounds [nan, 1.0] must be finite with low < high"),
        ({"low": [1.0, 0.0]}, "descriptor 'a': bounds [1.0, 1.0] must be finite with low < high"),
        ({"low": [-1.0, 6.0]}, "descriptor 'b': bounds [6.0, 5.0] must be finite with low < high"),
        ({"low": ["x", 0]}, "low and high must be sequences of numbers"),
        ({"dim": 1.5}, "dim must be an integer"),
        ({"extra": 1}, "unknown fields ['extra']"),
    ],
)
def test_bad_descriptors_are_value_errors_that_say_why(descriptor, message):
    with pytest.raises(ValueError) as e:
        spec(**descriptor)
    assert message in str(e.value)


def test_a_missing_descriptor_field_is_named():
    for k in ("kind", "low", "high", "names"):
        d = {"kind": "mean", "low": [0.0], "high": [1.0], "names": ["a"]}
        del d[k]
        with pytest.raises(ValueError, match=f"descriptor needs '{k}'"):
            task_spec("t", box_space([0], [1]), box_space([0], [1]), d, 0.0, 10, 0.1)


def test_bad_task_fields_are_value_errors():
    obs, act = box_space([0], [1]), box_space([0], [1])
    d = {"kind": "last", "low": [0.0], "high": [1.0], "names": ["a"]}
    with pytest.raises(ValueError, match="default_episode_len 0 must be an integer >= 1"):
        task_spec("t", obs, act, d, 0.0, 0, 0.1)
    with pytest.raises(ValueError, match="reward_offset nan must be finite"):
        task_spec("t", obs, act, d, math.nan, 10, 0.1)
    with pytest.raises(ValueError, match="dt 0.0 must be finite and > 0"):
        task_spec("t", obs, act, d, 0.0, 10, 0.0)
    with pytest.raises(ValueError, match="task name must be a non-empty string"):
        task_spec("", obs, act, d, 0.0, 10, 0.1)
