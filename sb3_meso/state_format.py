"""
A run's state as JSON and plain arrays: written and read back without pickle, so that reading it runs no code.

:func:`encode` turns a value into JSON-able nodes and a dict of NumPy arrays (stored by the caller in an ``.npz``,
read back with ``allow_pickle=False``); :func:`decode` rebuilds the value. Python's literals are themselves; every
other value is a one-key JSON object naming its kind:

- containers: ``list``, ``tuple``, ``dict`` (a list of key-value pairs, so that keys of any kind keep their type),
  ``ordered_dict``, ``deque`` (with its ``maxlen``);
- arrays and numbers: ``array`` (a key of the arrays), ``tensor`` (a CPU tensor, by its array), ``scalar`` (a
  NumPy scalar, by its dtype and value), ``dtype``;
- generators: ``generator`` (a NumPy ``Generator``, by its bit generator's state, itself JSON);
- the simulator: ``mujoco_data`` (a MuJoCo ``MjData``, by its arrays and time: :class:`MujocoState`);
- objects of the classes named in :data:`OBJECT_CLASSES` (spaces, SB3's schedules, noises and running statistics),
  rebuilt without calling their constructor: ``object.__new__``, then their attributes; references to the classes
  of :data:`CLASS_REFERENCES` (policy and buffer classes, activation functions), the enums of :data:`ENUMS` and the
  named tuples of :data:`NAMED_TUPLES`.

A value of any other kind is refused when it is encoded (:class:`StateFormatError` names where it is), and a node
naming a class outside these lists is refused when it is decoded, before anything of it is resolved: the names are
looked up in the lists, never imported from the node.

An array or generator met twice (the same object) is stored once and read back as one object (``same``).
"""

from __future__ import annotations

import collections
import enum
import functools
import importlib
import types
from dataclasses import dataclass
from typing import Any

import numpy as np

# Objects rebuilt attribute by attribute: classes whose instances are plain data (``module:qualname``)
OBJECT_CLASSES = frozenset(
    {
        "gymnasium.spaces.box:Box",
        "gymnasium.spaces.dict:Dict",
        "gymnasium.spaces.discrete:Discrete",
        "gymnasium.spaces.multi_binary:MultiBinary",
        "gymnasium.spaces.multi_discrete:MultiDiscrete",
        "stable_baselines3.common.noise:NormalActionNoise",
        "stable_baselines3.common.noise:OrnsteinUhlenbeckActionNoise",
        "stable_baselines3.common.noise:VectorizedActionNoise",
        "stable_baselines3.common.utils:ConstantSchedule",
        "stable_baselines3.common.utils:FloatSchedule",
        "stable_baselines3.common.utils:LinearSchedule",
        "stable_baselines3.common.running_mean_std:RunningMeanStd",
        # The zoo's learning-rate schedule (``lin_7.3e-4`` in a hyperparameter file)
        "rl_zoo3.utils:SimpleLinearSchedule",
    }
)
# Classes a run's settings refer to: the policy and buffer classes of the algorithms with exact checkpoints, the
# activation functions, optimizers and feature extractors of ``policy_kwargs``, and NumPy's scalar types (an action
# noise's ``dtype``)
CLASS_REFERENCES = frozenset(
    {
        "sb3_meso.meso.policies:MeSOPolicy",
        "sb3_meso.meso.policies:CnnPolicy",
        "sb3_meso.meso.policies:MultiInputPolicy",
        "stable_baselines3.sac.policies:SACPolicy",
        "stable_baselines3.sac.policies:CnnPolicy",
        "stable_baselines3.sac.policies:MultiInputPolicy",
        "stable_baselines3.td3.policies:TD3Policy",
        "stable_baselines3.td3.policies:CnnPolicy",
        "stable_baselines3.td3.policies:MultiInputPolicy",
        "sb3_contrib.tqc.policies:TQCPolicy",
        "sb3_contrib.tqc.policies:CnnPolicy",
        "sb3_contrib.tqc.policies:MultiInputPolicy",
        "sb3_contrib.crossq.policies:CrossQPolicy",
        "stable_baselines3.common.policies:ActorCriticPolicy",
        "stable_baselines3.common.policies:ActorCriticCnnPolicy",
        "stable_baselines3.common.policies:MultiInputActorCriticPolicy",
        "stable_baselines3.common.buffers:ReplayBuffer",
        "stable_baselines3.common.buffers:DictReplayBuffer",
        "stable_baselines3.common.buffers:NStepReplayBuffer",
        "stable_baselines3.common.buffers:RolloutBuffer",
        "stable_baselines3.common.buffers:DictRolloutBuffer",
        "torch.nn.modules.activation:ReLU",
        "torch.nn.modules.activation:Tanh",
        "torch.nn.modules.activation:ELU",
        "torch.nn.modules.activation:LeakyReLU",
        "torch.nn.modules.activation:SiLU",
        "torch.nn.modules.activation:GELU",
        "torch.nn.modules.activation:Sigmoid",
        "torch.nn.modules.activation:Softplus",
        "torch.optim.adam:Adam",
        "torch.optim.adamw:AdamW",
        "torch.optim.rmsprop:RMSprop",
        "torch.optim.sgd:SGD",
        "stable_baselines3.common.sb2_compat.rmsprop_tf_like:RMSpropTFLike",
        "stable_baselines3.common.torch_layers:FlattenExtractor",
        "stable_baselines3.common.torch_layers:NatureCNN",
        "stable_baselines3.common.torch_layers:CombinedExtractor",
        "numpy:float32",
        "numpy:float64",
    }
)
ENUMS = frozenset({"stable_baselines3.common.type_aliases:TrainFrequencyUnit"})
NAMED_TUPLES = frozenset({"stable_baselines3.common.type_aliases:TrainFreq"})
# NumPy's bit generators, by the name their state records
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")
_LITERALS = (type(None), bool, int, float, str)


class StateFormatError(ValueError):
    """A value this format cannot store, or a node it never writes (a forged or foreign file)."""


@dataclass
class MujocoState:
    """
    A MuJoCo simulator's state as stored: every array of its ``MjData`` by name, and its time. Copied into an
    env's own ``MjData`` by :meth:`copy_into`, so that its model and renderer keep pointing to it.
    """

    arrays: dict[str, np.ndarray]
    time: float

    @classmethod
    def of(cls, data: Any) -> MujocoState:
        arrays = {}
        for name in dir(data):
            if not name.startswith("_") and isinstance(value := getattr(data, name), np.ndarray):
                arrays[name] = value.copy()
        return cls(arrays, float(data.time))

    def copy_into(self, data: Any, model: Any) -> None:
        """
        Put this state into ``data`` (of ``model``). The arrays in MuJoCo's arena (contacts, constraint rows,
        islands: empty in a fresh ``MjData``) are rebuilt by the next ``mj_step`` and are left where their size
        differs; any other array must have its stored shape.
        """
        import mujoco

        fresh = mujoco.MjData(model)
        for name, array in self.arrays.items():
            target = getattr(data, name, None)
            if not isinstance(target, np.ndarray):
                raise StateFormatError(f"MuJoCo's MjData has no array {name!r:.60} (another MuJoCo version?)")
            if target.shape == array.shape:
                target[...] = array
            elif getattr(fresh, name).size != 0:
                raise StateFormatError(
                    f"MuJoCo's MjData.{name} has shape {target.shape}, the stored state {array.shape} (another model?)"
                )
        data.time = self.time


def _name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _listed(name: Any, allowed: frozenset[str], kind: str) -> type:
    """The class ``name`` of ``allowed``, resolved only once it is found there."""
    if not isinstance(name, str) or name not in allowed:
        raise StateFormatError(f"it names {kind} {name!r:.80}, which this format never stores")
    module, qualname = name.split(":")
    return getattr(importlib.import_module(module), qualname)


class _Encoder:
    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = arrays
        # Arrays and generators already stored, by id (the objects are kept alive with them)
        self.seen: dict[int, tuple[Any, int]] = {}

    def shared(self, value: Any, make_node: Any) -> dict[str, Any]:
        """The node ``make_node()`` makes of ``value``, numbered; or a reference to the one stored before."""
        if id(value) in self.seen:
            return {"same": self.seen[id(value)][1]}
        number = len(self.seen)
        self.seen[id(value)] = (value, number)
        return {**make_node(), "id": number}

    def array(self, array: np.ndarray, where: str) -> str:
        if array.dtype.hasobject or array.dtype.names is not None:
            raise StateFormatError(f"{where} is an array of dtype {array.dtype}, which this format does not store")
        key = f"a{len(self.arrays)}"
        self.arrays[key] = array
        return key

    def encode(self, value: Any, where: str) -> Any:
        kind = type(value)
        if kind in _LITERALS:
            return value
        if kind is list:
            return {"list": [self.encode(item, f"{where}[{i}]") for i, item in enumerate(value)]}
        if kind is tuple:
            return {"tuple": [self.encode(item, f"{where}[{i}]") for i, item in enumerate(value)]}
        if kind in (dict, collections.OrderedDict):
            pairs = [
                [self.encode(key, f"{where} (a key)"), self.encode(item, f"{where}[{key!r}]")] for key, item in value.items()
            ]
            return {"dict" if kind is dict else "ordered_dict": pairs}
        if kind is collections.deque:
            return {"deque": [self.encode(item, f"{where}[{i}]") for i, item in enumerate(value)], "maxlen": value.maxlen}
        if kind is np.ndarray:
            return self.shared(value, lambda: {"array": self.array(value, where)})
        if isinstance(value, np.generic):
            if value.dtype.hasobject or value.dtype.names is not None:
                raise StateFormatError(f"{where} is a NumPy scalar of dtype {value.dtype}, which this format does not store")
            return {"scalar": value.dtype.str, "value": value.item()}
        if isinstance(value, np.dtype):
            if value.hasobject or value.names is not None:
                raise StateFormatError(f"{where} is the dtype {value}, which this format does not store")
            return {"dtype": value.str}
        if kind is np.random.Generator:
            return self.shared(value, lambda: {"generator": self.encode(value.bit_generator.state, f"{where}'s state")})
        return self._encode_other(value, kind, where)

    def _encode_other(self, value: Any, kind: type, where: str) -> Any:
        import torch as th

        if isinstance(value, th.Tensor):
            if kind is not th.Tensor or value.device.type != "cpu" or value.requires_grad:
                raise StateFormatError(f"{where} is a {kind.__name__} on {value.device}, not a plain CPU tensor")
            return {"tensor": self.array(value.numpy(), where)}
        if kind.__module__.startswith("mujoco") and kind.__name__ == "MjData":
            state = MujocoState.of(value)
            return {"mujoco_data": self.encode(state.arrays, f"{where}'s arrays"), "time": state.time}
        if isinstance(value, type) and _name(value) in CLASS_REFERENCES:
            return {"class": _name(value)}
        if isinstance(value, enum.Enum) and _name(kind) in ENUMS:
            return {"enum": _name(kind), "member": value.name}
        if isinstance(value, tuple) and _name(kind) in NAMED_TUPLES:
            return {"named_tuple": _name(kind), "fields": self.encode(tuple(value), where)}
        if _name(kind) in OBJECT_CLASSES:
            return {"object": _name(kind), "attributes": self.encode(dict(vars(value)), f"{where} ({kind.__name__})")}
        if isinstance(value, type):
            what = f"the class {_name(value)}, which this format does not name (it names only the classes of its lists)"
        elif isinstance(value, (types.FunctionType, types.MethodType, types.BuiltinFunctionType, functools.partial)):
            what = f"a function ({_name(kind)}: code, such as a lambda or a closure), which this format does not store"
        else:
            what = f"a {_name(kind)}, which this format does not store"
        raise StateFormatError(f"{where} is {what}")


class _Decoder:
    def __init__(self, arrays: Any):
        self.arrays = arrays
        self.seen: dict[int, Any] = {}

    def array(self, key: Any) -> np.ndarray:
        if not isinstance(key, str) or key not in self.arrays:
            raise StateFormatError(f"it refers to an array {key!r:.40} that the arrays file does not hold")
        return self.arrays[key]

    def numbered(self, node: dict[str, Any], value: Any) -> Any:
        self.seen[node["id"]] = value
        return value

    def decode(self, node: Any) -> Any:
        if type(node) in _LITERALS:
            return node
        if type(node) is not dict or not node:
            raise StateFormatError(f"it holds {type(node).__name__} {node!r:.60}, which this format never writes")
        kind = next(iter(node))
        decode = self.decode
        if kind == "list":
            return [decode(item) for item in node["list"]]
        if kind == "tuple":
            return tuple(decode(item) for item in node["tuple"])
        if kind in ("dict", "ordered_dict"):
            pairs = [(decode(key), decode(item)) for key, item in node[kind]]
            return dict(pairs) if kind == "dict" else collections.OrderedDict(pairs)
        if kind == "deque":
            return collections.deque((decode(item) for item in node["deque"]), maxlen=node["maxlen"])
        if kind == "same":
            if node["same"] not in self.seen:
                raise StateFormatError(f"it refers to an object {node['same']!r:.20} stored nowhere before")
            return self.seen[node["same"]]
        if kind == "array":
            return self.numbered(node, self.array(node["array"]))
        if kind == "scalar":
            return np.dtype(node["scalar"]).type(node["value"])
        if kind == "dtype":
            return np.dtype(node["dtype"])
        if kind == "generator":
            return self.numbered(node, _generator(decode(node["generator"])))
        if kind == "tensor":
            import torch as th

            return th.from_numpy(np.array(self.array(node["tensor"])))
        if kind == "mujoco_data":
            return MujocoState(decode(node["mujoco_data"]), float(node["time"]))
        if kind == "class":
            return _listed(node["class"], CLASS_REFERENCES, "the class")
        if kind == "enum":
            return _listed(node["enum"], ENUMS, "the enum")[node["member"]]
        if kind == "named_tuple":
            return _listed(node["named_tuple"], NAMED_TUPLES, "the named tuple")(*decode(node["fields"]))
        if kind == "object":
            cls = _listed(node["object"], OBJECT_CLASSES, "the class")
            instance = object.__new__(cls)
            vars(instance).update(decode(node["attributes"]))
            return instance
        raise StateFormatError(f"it holds a node of kind {kind!r:.40}, which this format never writes")


def _generator(state: Any) -> np.random.Generator:
    name = state.get("bit_generator") if isinstance(state, dict) else None
    if name not in _BIT_GENERATORS:
        raise StateFormatError(f"it holds a generator of the bit generator {name!r:.40}, which NumPy does not have")
    bit_generator = getattr(np.random, name)()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def encode(value: Any, arrays: dict[str, np.ndarray], where: str) -> Any:
    """
    ``value`` as JSON-able nodes; its arrays are added to ``arrays`` under the keys the nodes name.

    :param where: what ``value`` is, for the refusal (``"the state of Monitor"``)
    :raise StateFormatError: ``value`` holds something this format does not store, named with where it is
    """
    return _Encoder(arrays).encode(value, where)


def decode(node: Any, arrays: Any) -> Any:
    """
    The value :func:`encode` stored as ``node``, with its ``arrays`` (a mapping, such as an opened ``.npz``).

    :raise StateFormatError: ``node`` holds what this format never writes (a class outside the lists, say)
    """
    try:
        return _Decoder(arrays).decode(node)
    except (KeyError, TypeError, ValueError, AttributeError, StopIteration) as error:
        if isinstance(error, StateFormatError):
            raise
        raise StateFormatError(f"it is malformed ({type(error).__name__}: {error})") from error
