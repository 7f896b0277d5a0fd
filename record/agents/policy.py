"""Agents: any Stable-Baselines3 discrete-action MLP policy zip (without unpickling), or a function.

:func:`load_agent` reads an SB3 zip and detects the algorithm from it: DQN and QR-DQN give
Q-values (QR-DQN's are the mean over its quantiles, as its ``predict``), PPO, A2C and MaskablePPO
give action probabilities (the policy's categorical distribution, a softmax of its logits). Any
``net_arch`` and any of the activations in :data:`ACTIVATIONS` are supported; CNN, multi-input
and recurrent policies, non-flatten feature extractors and non-discrete action spaces are
refused with one error naming the model file.

What is trusted from the zip: the ``policy.pth`` tensors, read with ``torch.load(weights_only=True)``
(no pickled objects), and the plain-JSON entries of ``data`` (observation shape, ``net_arch``,
the readable names SB3 writes beside each pickled entry). The cloudpickled entries (spaces,
schedules, classes) are never unpickled: a class name is read off the pickle's opcodes. Every
member is read with a cap on its decompressed size (:data:`MAX_MEMBER_BYTES`), so a zip bomb is
refused before it fills memory.

The forward pass is evaluated here in numpy float64 with a fixed summation order, not by torch:
torch's float32 matrix products take CPU-specific kernels whose last bits differ from one machine
to another, and a log re-recorded elsewhere must be byte-identical. Products of float32 weights
and inputs are exact in float64, and each output is summed input by input in one fixed order
(:func:`linear`), so the network's outputs do not depend on BLAS or torch (they agree with SB3's
float32 torch outputs to about 1e-6 relative). Activations and the PPO softmax are numpy ufuncs.

:class:`FunctionAgent` wraps a user's own ``obs -> q_values | probs`` function; user code runs
only when the user names it (``scps record --policy package.module:function``).
"""

from __future__ import annotations

import base64
import importlib
import inspect
import io
import json
import os
import pickletools
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from record.logs.hashing import sha256_file
from scps.errors import FieldError, ScpsError

#: No member of a model zip (nor of the torch archive inside ``policy.pth``) is read beyond this
#: many decompressed bytes: far above any MLP policy for highway-env (the shipped one is ~50 KB).
MAX_MEMBER_BYTES = 64 * 1024 * 1024
#: What an agent's output is.
OUTPUTS = ("q_values", "probs")
#: :func:`linear` lays out at most this many terms at once (4 MiB of float64).
LINEAR_BLOCK_VALUES = 1 << 19


class ModelError(ScpsError):
    """A model file that is missing, corrupt or not a supported SB3 discrete-action MLP policy."""


# ----------------------------------------------------------------------------- the forward pass
def linear(x: np.ndarray, weight_t: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """``x @ weight_t + bias`` summed in one fixed order, the same on every machine.

    Args:
        x: (B, I) float64 inputs.
        weight_t: (I, O) float64 transposed weight.
        bias: (O,) float64 bias.

    Returns:
        (B, O) float64: ``((bias + x[:, 0] w_0) + x[:, 1] w_1) + ...``, input by input. Elementwise
        numpy operations only (no BLAS, whose blocking and kernels depend on the CPU): the terms
        of up to LINEAR_BLOCK_VALUES outputs are laid out as (rows, 1 + I, O), the bias first,
        and reduced over the middle axis, which numpy adds row after row (a reduction over a
        non-innermost axis is never pairwise). With O = 1 that axis would be innermost, so
        single-output layers add input by input in a loop.
    """
    rows, inputs = x.shape
    outputs = weight_t.shape[1]
    if outputs < 2:
        return _linear_loop(x, weight_t, bias)
    block = max(1, LINEAR_BLOCK_VALUES // ((inputs + 1) * outputs))
    out = np.empty((rows, outputs))
    terms = np.empty((min(block, rows), inputs + 1, outputs))
    for start in range(0, rows, block):
        chunk = x[start:start + block]
        view = terms[:len(chunk)]
        view[:, 0] = bias
        np.multiply(chunk[:, :, None], weight_t, out=view[:, 1:])
        np.add.reduce(view, axis=1, out=out[start:start + len(chunk)])
    return out



def _linear_loop(x: np.ndarray, weight_t: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """:func:`linear` input by input (one numpy operation pair per input)."""
    out = np.broadcast_to(bias, (x.shape[0], bias.shape[0])).copy()
    term = np.empty_like(out)
    for i in range(weight_t.shape[0]):
        np.multiply(x[:, i, None], weight_t[i], out=term)
        out += term
    return out


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0)


def _leaky_relu(x: np.ndarray) -> np.ndarray:
    return np.where(x >= 0.0, x, 0.01 * x)  # torch's default negative_slope


def _elu(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0.0, x, np.expm1(np.minimum(x, 0.0)))  # alpha = 1


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


#: torch.nn activation classes (constructed with their defaults, as SB3 does) -> numpy function
ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "ReLU": _relu, "Tanh": np.tanh, "LeakyReLU": _leaky_relu, "ELU": _elu, "Sigmoid": _sigmoid,
    "SiLU": lambda x: x * _sigmoid(x), "Identity": lambda x: x,
}


def _mlp(x: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]],
         activation: Callable[[np.ndarray], np.ndarray], activate_last: bool) -> np.ndarray:
    for position, (weight_t, bias) in enumerate(layers):
        x = linear(x, weight_t, bias)
        if activate_last or position < len(layers) - 1:
            x = activation(x)
    return x


def logits_to_probs(logits: np.ndarray) -> np.ndarray:
    """(..., K) probabilities of a categorical distribution with these logits (softmax)."""
    z = np.exp(logits - logits.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


# ----------------------------------------------------------------------------- agents
@dataclass
class QPolicy:
    """A Stable-Baselines3 discrete-action MLP policy as float64 layers (no torch at run time).

    Attributes:
        path: the zip it came from.
        sha256: the zip's sha256.
        obs_shape: observation shape, e.g. (5, 5).
        n_actions: number of discrete actions.
        layers: ``(weight_t (I, O), bias (O,))`` float64 per Linear layer, in order; the last is
            the output head (Q-values, quantiles or logits).
        algorithm: ``DQN``, ``QR-DQN``, ``PPO``, ``A2C`` or ``MaskablePPO``.
        activation: name of the activation between layers (a key of :data:`ACTIVATIONS`).
        n_quantiles: QR-DQN's quantiles per action (1 otherwise).
    """

    path: Path
    sha256: str
    obs_shape: tuple[int, ...]
    n_actions: int
    layers: list[tuple[np.ndarray, np.ndarray]]
    algorithm: str = "DQN"
    activation: str = "ReLU"
    n_quantiles: int = 1

    @property
    def name(self) -> str:
        """The model file, for messages."""
        return str(self.path)

    @property
    def output(self) -> str:
        """``q_values`` (DQN, QR-DQN) or ``probs`` (actor-critic policies)."""
        return "q_values" if self.algorithm in ("DQN", "QR-DQN") else "probs"

    def _flat(self, obs: np.ndarray) -> tuple[np.ndarray, bool]:
        obs = np.asarray(obs)
        batch = obs.ndim > len(self.obs_shape)
        if obs.shape[batch:] != self.obs_shape:
            raise ModelError(f"model file {self.name!r} takes observations of shape "
                             f"{self.obs_shape}, got {obs.shape[batch:]}")
        flat = obs.astype(np.float32).reshape(-1, int(np.prod(self.obs_shape)))
        return flat.astype(np.float64), batch

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The agent's output (:attr:`output`) for one observation -> (K,), or a batch -> (B, K)."""
        x, batch = self._flat(obs)
        activation = ACTIVATIONS[self.activation]
        if self.output == "probs":
            hidden = _mlp(x, self.layers[:-1], activation, activate_last=True)
            out = logits_to_probs(linear(hidden, *self.layers[-1]))
        else:
            out = _mlp(x, self.layers, activation, activate_last=False)
            if self.n_quantiles > 1:  # (B, n_quantiles, K), as QuantileNetwork.forward views it
                out = out.reshape(len(out), self.n_quantiles, self.n_actions).mean(axis=1)
        return out if batch else out[0]

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q-values of one observation (obs_shape) -> (n_actions,), or a batch (B, *obs_shape)."""
        if self.output != "q_values":
            raise ModelError(f"model file {self.name!r} is a {self.algorithm} policy: it gives "
                             "action probabilities, not Q-values")
        return self(obs)


@dataclass
class FunctionAgent:
    """A user's own policy function ``obs -> q_values | probs`` as an agent.

    Attributes:
        function: the callable; it gets one observation and returns K numbers.
        output: ``q_values`` or ``probs`` (what the function returns).
        name: for messages and log metadata (``package.module:function``).
        sha256: sha256 of the function's source file ("" when it has none).
    """

    function: Callable[[np.ndarray], Any]
    output: str = "q_values"
    name: str = ""
    sha256: str = ""
    obs_shape: tuple[int, ...] | None = field(default=None)
    algorithm: str = "function"

    def __post_init__(self) -> None:
        if not callable(self.function):
            raise ScpsError(f"FunctionAgent: function must be callable, got {self.function!r}")
        if self.output not in OUTPUTS:
            raise ScpsError(f"FunctionAgent: output must be one of {OUTPUTS}, got {self.output!r}")
        if not self.name:
            self.name = _qualified_name(self.function)
        if not self.sha256:
            self.sha256 = _source_sha256(self.function)

    @property
    def n_actions(self) -> int:
        """The five discrete meta-actions."""
        from scps.costs import NUM_ACTIONS

        return NUM_ACTIONS

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The function's output for one observation, checked: (K,) finite float64.

        The function gets its own copy of ``obs``: one that changes it in place never changes
        the observation that is logged or decided on."""
        try:
            raw = self.function(np.array(obs, copy=True))
        except (Exception, SystemExit) as err:  # the user's code may raise (or exit) anything
            what = (f"called sys.exit({err.code!r})" if isinstance(err, SystemExit)
                    else f"raised {type(err).__name__}: {err}")
            raise ScpsError(f"policy {self.name} {what}"[:500]) from None
        try:
            out = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as err:
            raise ScpsError(f"policy {self.name}: its output is not an array of numbers: {err}") \
                from None
        if out.shape != (self.n_actions,) or not np.isfinite(out).all():
            raise ScpsError(f"policy {self.name} must return {self.n_actions} finite "
                            f"{self.output}, got {np.array2string(out, threshold=10)}")
        return out

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """The Q-values of one observation (only for ``output="q_values"``)."""
        if self.output != "q_values":
            raise ScpsError(f"policy {self.name} gives probabilities, not Q-values")
        return self(obs)


#: what an agent can be: a loaded SB3 zip or a user function
Agent = QPolicy | FunctionAgent


def _qualified_name(function: Callable[..., Any]) -> str:
    module = getattr(function, "__module__", None) or "?"
    return f"{module}:{getattr(function, '__qualname__', type(function).__name__)}"


def _source_sha256(function: Callable[..., Any]) -> str:
    try:
        source = inspect.getsourcefile(function)
    except TypeError:
        return ""
    return sha256_file(Path(source)) if source and Path(source).is_file() else ""


def load_function(spec: str, output: str = "q_values") -> FunctionAgent:
    """Import ``package.module:function`` (this runs the user's module) as an agent.

    Raises:
        FieldError: naming the :class:`~record.runner.config.RunConfig` field that holds the value
            (``policy``: a malformed spec, a module that does not import, a missing or
            non-callable attribute; ``policy_output``: an unknown output).
    """
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise FieldError("policy", f"must be package.module:function, got {spec!r}")
    if output not in OUTPUTS:
        raise FieldError("policy_output", f"must be one of {', '.join(OUTPUTS)}, got {output!r}")
    try:
        module = importlib.import_module(module_name)
    except (Exception, SystemExit) as err:  # the user's module may raise anything importing
        raise FieldError("policy", f"{spec}: cannot import {module_name!r}: "
                         f"{type(err).__name__}: {err}") from None
    function: Any = module
    for part in attr.split("."):
        function = getattr(function, part, None)
    if not callable(function):
        raise FieldError("policy", f"{spec}: {module_name!r} has no callable {attr!r}")
    return FunctionAgent(function, output=output, name=spec)


# ----------------------------------------------------------------------------- reading a zip
def _read_member(path: Path, archive: zipfile.ZipFile, name: str) -> bytes:
    """One member's bytes, refusing more than MAX_MEMBER_BYTES decompressed (declared or real)."""
    try:
        info = archive.getinfo(name)
    except KeyError:
        raise ModelError(f"model file {str(path)!r} is not a Stable-Baselines3 zip: "
                         f"it has no {name!r}") from None
    if info.file_size > MAX_MEMBER_BYTES:
        raise ModelError(f"model file {str(path)!r}: {name!r} decompresses to {info.file_size} "
                         f"bytes, more than the {MAX_MEMBER_BYTES} allowed (a zip bomb?)")
    with archive.open(info) as handle:
        content = handle.read(MAX_MEMBER_BYTES + 1)
    if len(content) > MAX_MEMBER_BYTES:
        raise ModelError(f"model file {str(path)!r}: {name!r} decompresses to more than "
                         f"{MAX_MEMBER_BYTES} bytes (a zip bomb?)")
    return content


def _check_torch_archive(path: Path, weights: bytes) -> None:
    """policy.pth is itself a zip (torch's format): cap what torch would decompress from it."""
    try:
        with zipfile.ZipFile(io.BytesIO(weights)) as inner:
            total = sum(info.file_size for info in inner.infolist())
    except zipfile.BadZipFile:
        return  # torch's legacy format: torch.load reports it
    if total > MAX_MEMBER_BYTES:
        raise ModelError(f"model file {str(path)!r}: policy.pth decompresses to {total} bytes, "
                         f"more than the {MAX_MEMBER_BYTES} allowed (a zip bomb?)")


def _read_zip(path: Path) -> tuple[dict[str, Any], bytes]:
    if not path.is_file():
        raise ModelError(f"model file {str(path)!r} does not exist")
    try:
        with zipfile.ZipFile(path) as archive:
            raw_data = _read_member(path, archive, "data")
            weights = _read_member(path, archive, "policy.pth")
        data = json.loads(raw_data)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, json.JSONDecodeError, UnicodeDecodeError,
            OSError, EOFError, NotImplementedError, RuntimeError, ValueError) as err:
        raise ModelError(f"model file {str(path)!r} is not a Stable-Baselines3 zip: {err}") \
            from None
    if not isinstance(data, dict):
        raise ModelError(f"model file {str(path)!r}: its 'data' must be a JSON object, "
                         f"got a JSON {type(data).__name__}")
    _check_torch_archive(path, weights)
    return data, weights


def _pickled_class_name(entry: Any) -> str:
    """The ``module.Class`` a cloudpickled class entry names, read off its opcodes (no unpickling)."""
    if not isinstance(entry, dict) or not isinstance(entry.get(":serialized:"), str):
        return ""
    try:
        strings = [arg for op, arg, _ in pickletools.genops(base64.b64decode(entry[":serialized:"]))
                   if isinstance(arg, str) and op.name in (
                       "SHORT_BINUNICODE", "BINUNICODE", "UNICODE", "GLOBAL")]
    except Exception:  # any garbage (bad base64, truncated or unknown opcodes): no class name
        return ""
    if strings and " " in strings[0]:  # protocol < 4 GLOBAL: "module name"
        return strings[0].replace(" ", ".")
    return ".".join(strings[:2])


#: SB3 policy class -> (algorithm family, state-dict prefix of the MLP, head prefix or None)
_POLICIES: dict[str, tuple[str, str, str | None]] = {
    "stable_baselines3.dqn.policies.DQNPolicy": ("DQN", "q_net.q_net.", None),
    "sb3_contrib.qrdqn.policies.QRDQNPolicy": ("QR-DQN", "quantile_net.quantile_net.", None),
    "stable_baselines3.common.policies.ActorCriticPolicy":
        ("actor-critic", "mlp_extractor.policy_net.", "action_net."),
    "sb3_contrib.common.maskable.policies.MaskableActorCriticPolicy":
        ("MaskablePPO", "mlp_extractor.policy_net.", "action_net."),
}
_DEFAULT_ACTIVATION = {"DQN": "ReLU", "QR-DQN": "ReLU", "actor-critic": "Tanh",
                       "MaskablePPO": "Tanh"}


def _policy_family(path: Path, data: dict[str, Any]) -> tuple[str, str, str | None]:
    name = _pickled_class_name(data.get("policy_class"))
    if name in _POLICIES:
        return _POLICIES[name]
    short = name.rsplit(".", 1)[-1] or "unknown"
    why = ("recurrent policies are not supported" if "Recurrent" in short
           else "image (CNN) policies are not supported" if "Cnn" in short
           else "multi-input (dict observation) policies are not supported" if "MultiInput" in short
           else "supported: DQN, QR-DQN, PPO, A2C, MaskablePPO with MlpPolicy")
    raise ModelError(f"model file {str(path)!r}: unsupported policy class {short!r} ({why})")


def _readable(kwargs: dict[str, Any], key: str, default: str) -> str:
    """The class name SB3 wrote beside a pickled policy_kwargs entry (``"<class 'a.b.C'>"``)."""
    value = kwargs.get(key)
    if value is None:
        return default
    text = str(value)
    return text.rsplit(".", 1)[-1].rstrip("'>") if "<class" in text else text


def _check_spaces(path: Path, data: dict[str, Any]) -> tuple[int, ...]:
    action = data.get("action_space")
    action_type = str(action.get(":type:", "")) if isinstance(action, dict) else ""
    if not action_type.endswith(".Discrete'>"):
        raise ModelError(f"model file {str(path)!r}: the action space must be Discrete, "
                         f"got {action_type or action!r}"[:300])
    space = data.get("observation_space")
    space_type = str(space.get(":type:", "")) if isinstance(space, dict) else ""
    if not space_type.endswith(".Box'>"):
        raise ModelError(f"model file {str(path)!r}: the observation space must be a Box "
                         f"(multi-input policies are not supported), got {space_type or space!r}"
                         [:300])
    shape = space.get("_shape") if isinstance(space, dict) else None
    if not (isinstance(shape, list) and shape
            and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape)):
        raise ModelError(f"model file {str(path)!r}: observation shape {shape!r} is not a list "
                         "of positive integers")
    return tuple(shape)


def _load_state(path: Path, weights: bytes) -> dict[str, np.ndarray]:
    import torch

    try:
        state = torch.load(io.BytesIO(weights), weights_only=True, map_location="cpu")
    except Exception as err:  # torch raises a variety of types on corrupt tensors
        raise ModelError(f"model file {str(path)!r}: cannot read its weights: {err}") from None
    if not isinstance(state, dict):
        raise ModelError(f"model file {str(path)!r}: policy.pth does not hold a state dict")
    tensors: dict[str, np.ndarray] = {}
    for key, tensor in state.items():
        if not isinstance(tensor, torch.Tensor) or not tensor.is_floating_point():
            raise ModelError(f"model file {str(path)!r}: {key!r} is not a floating-point tensor")
        tensors[str(key)] = np.asarray(tensor.detach().cpu().numpy(), dtype=np.float64)
    return tensors


def _layer(path: Path, state: dict[str, np.ndarray], prefix: str,
           inputs: int) -> tuple[np.ndarray, np.ndarray]:
    """The transposed weight and the bias of the Linear layer ``prefix`` taking ``inputs``."""
    for part in ("weight", "bias"):
        if f"{prefix}{part}" not in state:
            raise ModelError(f"model file {str(path)!r}: policy.pth lacks the tensor "
                             f"{prefix}{part!s}")
    weight, bias = state[f"{prefix}weight"], state[f"{prefix}bias"]
    if weight.ndim != 2 or bias.shape != (weight.shape[0],) or weight.shape[1] != inputs:
        raise ModelError(f"model file {str(path)!r}: layer {prefix.rstrip('.')} has weight "
                         f"{weight.shape} and bias {bias.shape}; expected (outputs, {inputs}) "
                         "and a bias of (outputs,)")
    if not (np.isfinite(weight).all() and np.isfinite(bias).all()):
        raise ModelError(f"model file {str(path)!r}: layer {prefix.rstrip('.')} has NaN or "
                         "infinite weights")
    return weight.T.copy(), bias


def _mlp_layers(path: Path, state: dict[str, np.ndarray], prefix: str, inputs: int
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The Linear layers ``prefix{0,2,4,...}`` of an SB3 ``create_mlp`` Sequential."""
    indices = sorted({int(k[len(prefix):].split(".")[0]) for k in state
                      if k.startswith(prefix) and k[len(prefix):].split(".")[0].isdigit()})
    if indices != list(range(0, 2 * len(indices), 2)):
        raise ModelError(f"model file {str(path)!r}: the layers under {prefix!r} are "
                         f"{indices}, not SB3's Linear/activation sequence 0, 2, 4, ...")
    layers = []
    for index in indices:
        layers.append(_layer(path, state, f"{prefix}{index}.", inputs))
        inputs = layers[-1][1].shape[0]
    return layers


def _unexpected_keys(path: Path, state: dict[str, np.ndarray], used: set[str]) -> None:
    """Refuse parameters the rebuilt network would ignore (a custom extractor, normalisation)."""
    ignored = ("q_net_target.", "quantile_net_target.", "value_net.", "mlp_extractor.value_net.")
    extra = sorted(k for k in state if k not in used and not k.startswith(ignored))
    if extra:
        raise ModelError(f"model file {str(path)!r}: unsupported parameters {extra[:3]} "
                         "(only flatten + MLP policies are rebuilt)")


def load_agent(path: str | os.PathLike[str]) -> QPolicy:
    """Load any supported SB3 discrete-action MLP policy zip, without unpickling anything.

    Raises:
        ModelError: missing file, not a zip, a zip bomb, unsupported algorithm or architecture,
            missing or malformed tensors; the message names the model file.
    """
    path = Path(path)
    data, weights = _read_zip(path)
    family, prefix, head = _policy_family(path, data)
    kwargs = data.get("policy_kwargs") or {}
    if not isinstance(kwargs, dict):
        raise ModelError(f"model file {str(path)!r}: policy_kwargs is not a JSON object")
    activation = _readable(kwargs, "activation_fn", _DEFAULT_ACTIVATION[family])
    if activation not in ACTIVATIONS:
        raise ModelError(f"model file {str(path)!r}: unsupported activation_fn {activation!r} "
                         f"(supported: {', '.join(ACTIVATIONS)})")
    extractor = _readable(kwargs, "features_extractor_class", "FlattenExtractor")
    if extractor != "FlattenExtractor":
        raise ModelError(f"model file {str(path)!r}: unsupported features extractor "
                         f"{extractor!r} (only FlattenExtractor)")
    obs_shape = _check_spaces(path, data)
    state = _load_state(path, weights)
    layers = _mlp_layers(path, state, prefix, int(np.prod(obs_shape)))
    if head is not None:
        width = layers[-1][1].shape[0] if layers else int(np.prod(obs_shape))
        layers.append(_layer(path, state, head, width))
    if not layers:
        raise ModelError(f"model file {str(path)!r}: no '{prefix}*' weights in policy.pth")
    used = {f"{p}{part}" for p in [f"{prefix}{2 * i}." for i in range(len(layers))] + [str(head)]
            for part in ("weight", "bias")}
    _unexpected_keys(path, state, used)
    outputs = int(layers[-1][1].shape[0])
    n_quantiles = 1
    if family == "QR-DQN":
        declared = data.get("n_quantiles", kwargs.get("n_quantiles"))
        if not isinstance(declared, int) or declared < 1 or outputs % declared:
            raise ModelError(f"model file {str(path)!r}: n_quantiles {declared!r} does not "
                             f"divide the {outputs} outputs")
        n_quantiles = declared
    algorithm = family
    if family == "actor-critic":
        algorithm = "PPO" if "clip_range" in data else "A2C"
    return QPolicy(path, sha256_file(path), obs_shape, outputs // n_quantiles, layers,
                   algorithm=algorithm, activation=activation, n_quantiles=n_quantiles)


def load_policy(path: str | os.PathLike[str]) -> QPolicy:
    """:func:`load_agent` (kept for callers of the DQN-only loader)."""
    return load_agent(path)


def check_agent_env(agent: Agent, env: Any) -> None:
    """Check an agent against an environment before anything is recorded.

    Raises:
        ModelError: the model's action count or observation shape differs from the
            environment's (message names the model file and both values).
    """
    n = getattr(env.action_space, "n", None)
    if agent.n_actions != n:
        raise ModelError(f"model file {agent.name!r} has {agent.n_actions} actions but the "
                         f"environment has {n}")
    shape = tuple(env.observation_space.shape or ())
    if agent.obs_shape is not None and agent.obs_shape != shape:
        raise ModelError(f"model file {agent.name!r} takes observations of shape "
                         f"{agent.obs_shape} but the environment gives {shape}")
