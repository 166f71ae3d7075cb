"""The checkpoints' state format: every kind it stores comes back as it was, through JSON; nothing else is stored."""

import collections
import importlib
import json
import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import FloatSchedule, LinearSchedule

from sb3_meso.meso.policies import MeSOPolicy
from sb3_meso.state_format import StateFormatError, decode, encode


def round_trip(value):
    arrays = {}
    node = json.loads(json.dumps(encode(value, arrays, "the value")))
    return decode(node, arrays)


def test_literals_and_containers_keep_their_kinds():
    value = {
        "none": None,
        "flags": [True, False],
        "numbers": (1, -(2**70), 0.1, float("inf")),
        3: "an int key",
        (1, "a"): "a tuple key",
        "ordered": collections.OrderedDict(b=1, a=2),
        "deque": collections.deque([1.5, 2.5], maxlen=5),
    }
    back = round_trip(value)
    assert back == value
    assert type(back["numbers"]) is tuple and type(back["flags"]) is list
    assert type(back["ordered"]) is collections.OrderedDict and list(back["ordered"]) == ["b", "a"]
    assert back["deque"].maxlen == 5
    assert np.isnan(round_trip(float("nan")))


def test_arrays_scalars_and_tensors_come_back_bit_for_bit_and_shared_arrays_stay_shared():
    array = np.random.default_rng(0).normal(size=(3, 4)).astype(np.float32)
    value = {
        "array": array,
        "again": array,
        "bools": np.array([True, False]),
        "f32": np.float32(0.1),
        "i64": np.int64(-7),
        "bool": np.bool_(True),
        "dtype": np.dtype(np.float32),
        "tensor": th.get_rng_state(),
    }
    back = round_trip(value)
    assert back["array"].tobytes() == array.tobytes() and back["array"].dtype == np.float32
    assert back["again"] is back["array"]
    assert type(back["f32"]) is np.float32 and back["f32"] == np.float32(0.1)
    assert type(back["i64"]) is np.int64 and type(back["bool"]) is np.bool_
    assert back["dtype"] == np.float32
    assert th.equal(back["tensor"], th.get_rng_state()) and back["tensor"].dtype == th.uint8


def test_a_generator_continues_its_stream():
    generator = np.random.default_rng(123)
    generator.normal(size=5)
    back = round_trip(generator)
    assert back.normal(size=10).tobytes() == generator.normal(size=10).tobytes()


def test_spaces_schedules_noises_and_classes_come_back_as_they_were():
    space = gym.spaces.Box(low=-1.0, high=2.0, shape=(3,), dtype=np.float32, seed=4)
    schedule = FloatSchedule(LinearSchedule(1e-3, 1e-4, 0.5))
    noise = OrnsteinUhlenbeckActionNoise(np.zeros(2), 0.3 * np.ones(2))
    noise()
    value = {
        "space": space,
        "schedule": schedule,
        "noise": noise,
        "normal": NormalActionNoise(np.zeros(1), np.ones(1), dtype=np.float32),
        "train_freq": TrainFreq(1, TrainFrequencyUnit.STEP),
        "policy_class": MeSOPolicy,
        "activation": th.nn.ReLU,
    }
    back = round_trip(value)
    assert back["space"] == space and back["space"].sample().tobytes() == space.sample().tobytes()
    assert back["schedule"](0.3) == schedule(0.3)
    # The process goes on from where it was (its draws come from NumPy's global generator, set alike for both)
    generator_state = np.random.get_state()
    continued = back["noise"]()
    np.random.set_state(generator_state)
    assert continued.tobytes() == noise().tobytes()
    assert back["normal"]._dtype is np.float32
    assert back["train_freq"] == value["train_freq"] and type(back["train_freq"]) is TrainFreq
    assert back["policy_class"] is MeSOPolicy and back["activation"] is th.nn.ReLU


class _Opaque:
    pass


@pytest.mark.parametrize(
    "value, message",
    [
        (lambda progress: progress, r"the value\['f'\] is a function \(builtins:function: code, such as a lambda or"),
        (_Opaque(), r"the value\['f'\] is a test_state_format:_Opaque"),
        (_Opaque, r"the value\['f'\] is the class test_state_format:_Opaque, which this format does not name"),
        (np.array([object()]), r"the value\['f'\] is an array of dtype object"),
        ({1, 2}, r"the value\['f'\] is a builtins:set"),
        (th.zeros(2, requires_grad=True), r"the value\['f'\] is a Tensor on cpu, not a plain CPU tensor"),
    ],
    ids=["lambda", "object", "class", "object array", "set", "tensor with grad"],
)
def test_what_the_format_cannot_store_is_refused_naming_where_it_is(value, message):
    with pytest.raises(StateFormatError, match=message):
        encode({"f": value}, {}, "the value")


@pytest.mark.parametrize(
    "node, message",
    [
        ({"named_tuple": "posix:system", "fields": {"tuple": ["true"]}}, "names the named tuple 'posix:system'"),
        ({"object": "os:_wrap_close", "attributes": {"dict": []}}, "names the class 'os:_wrap_close'"),
        ({"class": "stable_baselines3.common.utils:os.system"}, "names the class 'stable_baselines3.common.utils:os.system'"),
        ({"enum": "subprocess:Popen", "member": "x"}, "names the enum 'subprocess:Popen'"),
        ({"pickle": "gASV"}, "a node of kind 'pickle', which this format never writes"),
        ({"same": 7}, "refers to an object 7 stored nowhere before"),
        ({"array": "a9"}, "refers to an array 'a9' that the arrays file does not hold"),
        ({"generator": {"dict": [["bit_generator", "os"]]}}, "the bit generator 'os', which NumPy does not have"),
        ([1, 2], "holds list"),
    ],
    ids=["named tuple", "object", "dotted class", "enum", "unknown kind", "same", "array", "generator", "bare list"],
)
def test_a_node_the_format_never_writes_is_refused_before_anything_is_resolved(node, message, tmp_path, monkeypatch):
    imported = []
    monkeypatch.setattr(importlib, "import_module", lambda name: imported.append(name))
    monkeypatch.setattr(os, "system", lambda command: pytest.fail(f"os.system ran {command!r}"))
    with pytest.raises(StateFormatError, match=message):
        decode(node, {})
    assert imported == []
